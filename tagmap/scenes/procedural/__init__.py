"""Procedural apartments with ground truth, rendered along a walk-through into a scene folder.

The repository cannot ship third-party images, so the demo, the pipeline tests and the
evaluation run on scenes generated here, deterministically from a seed:

- ``generate_apartment(seed, n_rooms)`` lays out 1..10 named rooms on a grid (``kitchen``,
  ``living room``, ``bedroom``, ...: RAM tags), joins rooms by doors (a walk order visits every
  room through doors), places furniture whose class names are RAM tags (``fridge``, ``couch``,
  ``bed``, ``toilet bowl``, ...) and builds one triangle mesh with an instance id and a material
  per triangle. Room structure (floor, walls, jambs, ceiling) is one ``region`` instance per
  room; furniture instances are ``object`` instances.
- ``render_walkthrough(apartment, out_dir, n_frames, ...)`` raycasts the mesh with open3d's
  ``RaycastingScene`` along a smooth walk (camera at about 1.5 m, orbiting each room looking
  inwards, then walking through the door to the next room) into RGB, depth (uint16 mm) and
  per-pixel instance ids, and writes the label-carrying scene folder (docs/scene-format.md).

Textures are evaluated at the 3D hit point of each ray (world-anchored: the same surface point
has the same colour from every view), from multi-octave value noise mixed with planks, tiles,
spots and stripes, times view-independent Lambert shading from one light per room. That gives
SIFT hundreds of repeatable features per frame, so pycolmap SfM registers the frames.

Modules: ``layout`` (rooms, doors, furniture, the apartment), ``catalogue`` (furniture specs per
room class), ``placement``, ``apartment`` (``generate_apartment``), ``walk`` (the camera path),
``materials``, ``geometry`` and ``render`` (``render_walkthrough``, ``generate_scene``).
"""

from tagmap.scenes.procedural.apartment import generate_apartment
from tagmap.scenes.procedural.catalogue import ROOM_FURNITURE, Spec
from tagmap.scenes.procedural.layout import GENERATOR_VERSION, MAX_ROOMS, Apartment, Door, Furniture, Room
from tagmap.scenes.procedural.render import default_intrinsics, generate_scene, render_walkthrough
from tagmap.scenes.procedural.walk import camera_pose, walkthrough_poses

__all__ = [
    "GENERATOR_VERSION",
    "MAX_ROOMS",
    "ROOM_FURNITURE",
    "Apartment",
    "Door",
    "Furniture",
    "Room",
    "Spec",
    "camera_pose",
    "default_intrinsics",
    "generate_apartment",
    "generate_scene",
    "render_walkthrough",
    "walkthrough_poses",
]
