"""tagmap's label-carrying scene folder (docs/scene-format.md) as an input of the pipeline.

The folder format itself is read and written by ``tagmap.scenes.scene_folder``; this reader turns
it into the canonical frame table (absolute paths, the instances file for the labels tagger, the
world up axis and the mesh path).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import input_description


def is_scene_folder(scene: Path) -> bool:
    cameras = scene / "cameras.json"
    if not cameras.is_file():
        return False
    try:
        return json.loads(cameras.read_text()).get("format") == "tagmap-scene"
    except (json.JSONDecodeError, AttributeError, OSError):
        return False


def read_scene_folder_frames(scene: Path) -> FrameTable:
    from tagmap.scenes.scene_folder import read_scene_folder

    sf = read_scene_folder(scene, check_files=False)
    frames = [
        Frame(
            frame_id=f.frame_id,
            image_path=str(Path(f.image_path).resolve()),
            depth_path=None if f.depth_path is None else str(Path(f.depth_path).resolve()),
            labels_path=None if f.labels_path is None else str(Path(f.labels_path).resolve()),
            T_world_cam=f.T_world_cam,
            intrinsics=f.intrinsics,
        )
        for f in sf.frames
    ]
    instances = scene / "instances.json"
    return FrameTable(
        frames=frames,
        source_format="scene_folder",
        depth_scale=float(sf.depth_scale),
        pose_convention="camera_to_world OpenCV (tagmap scene folder)",
        world_up=None if sf.world_up is None else [float(v) for v in np.asarray(sf.world_up).reshape(3)],
        instances_path=str(instances) if instances.is_file() else None,
        mesh_path=None if sf.mesh_path is None else str(Path(sf.mesh_path).resolve()),
        scene_dir=str(scene),
        extra={
            "input": input_description(
                "tagmap scene folder",
                "cameras.json",
                "cameras.json",
                "depth/" if all(f.depth_path for f in frames) else "none",
                labels="labels/" if frames and all(f.labels_path for f in frames) else "none",
            )
        },
    )


READER = Reader(
    "scene_folder", read=lambda scene, req: read_scene_folder_frames(scene), detect=is_scene_folder, order=10
)
