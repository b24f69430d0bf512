"""NYU-style RGB-D folders as slambook2 ships them: ``color/``, ``depth/`` and ``pose.txt``.

Layout (gaoxiang12/slambook2 ``ch5/rgbd``; the shared sample ``nyu_dining_room_slambook2``):
``color/1.png ...`` (RGB), ``depth/1.pgm ...`` (16-bit PGM, millimetres, 0 = invalid; PNG is
accepted too) and ``pose.txt`` with one line per colour image in natural order,
``tx ty tz qx qy qz qw``: camera-to-world, OpenCV axes, metres (``pose_convention
world_to_camera`` inverts them). The layout carries no intrinsics (the sample's are in its
README and the source's ``joinMap.cpp``), so ``--intrinsics-file`` is required: without it the
reader refuses in one line (no guessed camera: docs/inputs.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import (
    DEPTH_EXTENSIONS,
    input_description,
    layout_intrinsics,
    list_images,
    pose_from_quaternion,
)

LAYOUT = "NYU/slambook2"


def is_nyu(scene: Path) -> bool:
    return (scene / "pose.txt").is_file() and bool(list_images(scene / "color")) and (scene / "depth").is_dir()


def read_pose_lines(path: Path, n_expected: int | None = None) -> list[np.ndarray]:
    """``tx ty tz qx qy qz qw`` per line (blank and ``#`` lines skipped) -> 4x4 transforms."""
    poses = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            vals = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            vals = []
        if len(vals) != 7:
            raise InputError(f"{path}: line {number} is not 'tx ty tz qx qy qz qw' (7 numbers); fix the line")
        poses.append(pose_from_quaternion(vals[:3], vals[3:]))
    if n_expected is not None and len(poses) != n_expected:
        raise InputError(
            f"{path}: {len(poses)} poses for {n_expected} colour images; give one line per image of color/, in order"
        )
    return poses


def read_nyu(
    scene_dir: str | Path, intrinsics_file: str | Path | None = None, pose_convention: str | None = None
) -> FrameTable:
    scene = Path(scene_dir).resolve()
    colors = list_images(scene / "color")
    if not colors:
        raise InputError(f"{scene}: no images in color/; an NYU/slambook2 folder needs color/, depth/ and pose.txt")
    intr = layout_intrinsics(intrinsics_file, colors[0], LAYOUT, scene)
    poses = read_pose_lines(scene / "pose.txt", len(colors))
    depth_by_stem = {p.stem: p for p in sorted((scene / "depth").iterdir()) if p.suffix.lower() in DEPTH_EXTENSIONS}
    frames = []
    for color, T in zip(colors, poses, strict=True):
        depth = depth_by_stem.get(color.stem)
        if depth is None:
            raise InputError(f"{scene / 'depth'}: no depth image for color/{color.name}; add depth/{color.stem}.pgm")
        if pose_convention == "world_to_camera" and np.all(np.isfinite(T)):
            T = np.linalg.inv(T)
        frames.append(Frame(color.stem, str(color), str(depth), T_world_cam=T, intrinsics=intr))
    convention = pose_convention or "camera_to_world"
    return FrameTable(
        frames=frames,
        source_format="nyu",
        depth_scale=1000.0,
        pose_convention=f"{convention} OpenCV (pose.txt: tx ty tz qx qy qz qw)",
        scene_dir=str(scene),
        extra={
            "input": input_description(LAYOUT, "pose.txt", "--intrinsics-file", "depth/ mm"),
            "pose_file": str(scene / "pose.txt"),
        },
    )


READER = Reader(
    "nyu",
    read=lambda scene, req: read_nyu(scene, req.intrinsics_file, req.pose_convention),
    detect=is_nyu,
    order=42,
)
