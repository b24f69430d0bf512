"""Scenes with ground truth: the label-carrying scene folder format and the procedural apartments.

``tagmap.scenes.scene_folder`` reads and writes the folder format (docs/scene-format.md);
``tagmap.scenes.procedural`` generates seeded apartments and renders walk-throughs into it.
"""

from tagmap.scenes.scene_folder import (
    SceneFolder,
    SceneFrame,
    SceneInstance,
    SceneRoom,
    read_scene_folder,
    write_cameras_json,
    write_instances_json,
)

__all__ = [
    "SceneFolder",
    "SceneFrame",
    "SceneInstance",
    "SceneRoom",
    "read_scene_folder",
    "write_cameras_json",
    "write_instances_json",
]
