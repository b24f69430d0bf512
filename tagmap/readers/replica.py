"""Replica sequences as NICE-SLAM distributes them: ``results/`` and ``traj.txt``.

Layout (cvg/nice-slam: ``src/utils/datasets.py`` class ``Replica``, ``configs/Replica/replica.yaml``):
``results/frame000000.jpg ...`` (RGB), ``results/depth000000.png ...`` (16-bit PNG,
``png_depth_scale`` 6553.5 units per metre) and ``traj.txt``: one camera-to-world 4x4 per line
(16 numbers, row-major), one line per frame in order, OpenCV camera axes (NICE-SLAM flips the y
and z columns to reach its own OpenGL-style axes, as it does for ScanNet's OpenCV poses), metres.
The folder holds no intrinsics: the camera is the one NICE-SLAM's Replica config gives for every
scene, 1200x680, fx = fy = 600, cx 599.5, cy 339.5 (taken as given: half a pixel is not worth
more, docs/conventions.md). Images of another size with the same aspect ratio get scaled
intrinsics; another aspect ratio needs ``--intrinsics-file``, which also overrides the default.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import image_size, input_description, natural_key, parse_matrix, read_intrinsics_file
from tagmap.viewpoints import Intrinsics

LAYOUT = "Replica/NICE-SLAM"
NICE_SLAM_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)  # configs/Replica/replica.yaml
DEPTH_SCALE = 6553.5  # png_depth_scale of the same config


def _numbered(folder: Path, prefix: str, suffix: str) -> list[Path]:
    files = [p for p in folder.glob(f"{prefix}*{suffix}") if p.is_file() and p.stem[len(prefix) :].isdigit()]
    return sorted(files, key=lambda p: natural_key(p.name))


def is_replica(scene: Path) -> bool:
    return (scene / "traj.txt").is_file() and bool(_numbered(scene / "results", "frame", ".jpg"))


def read_trajectory(path: Path) -> list[np.ndarray]:
    poses = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        T = parse_matrix(line, (4, 4))
        if T is None:
            raise InputError(f"{path}: line {number} is not a 4x4 matrix (16 numbers); fix the line")
        poses.append(T)
    return poses


def read_replica(scene_dir: str | Path, intrinsics_file: str | Path | None = None) -> FrameTable:
    scene = Path(scene_dir).resolve()
    results = scene / "results"
    colors = _numbered(results, "frame", ".jpg")
    if not colors:
        raise InputError(f"{results}: no frame*.jpg images; a Replica/NICE-SLAM scene needs results/ and traj.txt")
    poses = read_trajectory(scene / "traj.txt")
    if len(poses) < len(colors):
        raise InputError(
            f"{scene / 'traj.txt'}: {len(poses)} poses for {len(colors)} frames in results/; give one line per frame"
        )
    w, h = image_size(colors[0])
    if intrinsics_file is not None:
        intr, source = read_intrinsics_file(intrinsics_file, w, h), "--intrinsics-file"
    else:
        intr, source = NICE_SLAM_INTRINSICS, "NICE-SLAM Replica config (600, 600, 599.5, 339.5 at 1200x680)"
        if abs(w / h - intr.width / intr.height) > 1e-3:
            raise InputError(
                f"{colors[0]}: {w}x{h} is not the NICE-SLAM Replica camera's 1200x680 aspect ratio; "
                "pass --intrinsics-file with this camera's fx fy cx cy"
            )
    depth_by_index = {p.stem[len("depth") :]: p for p in _numbered(results, "depth", ".png")}
    frames = []
    for color, T in zip(colors, poses):
        index = color.stem[len("frame") :]
        depth = depth_by_index.get(index)
        if depth_by_index and depth is None:
            raise InputError(f"{results}: no depth{index}.png for {color.name}; add it or remove the depth images")
        frames.append(Frame(color.stem, str(color), None if depth is None else str(depth), T_world_cam=T,
                            intrinsics=intr))  # fmt: skip
    return FrameTable(
        frames=frames,
        source_format="replica",
        depth_scale=DEPTH_SCALE if depth_by_index else None,
        pose_convention="camera_to_world OpenCV (NICE-SLAM traj.txt, one 4x4 per line)",
        scene_dir=str(scene),
        extra={
            "input": input_description(
                LAYOUT, "traj.txt", source, "results/depth*.png (6553.5 per metre)" if depth_by_index else "none"
            ),
            "pose_file": str(scene / "traj.txt"),
        },
    )


READER = Reader(
    "replica", read=lambda scene, req: read_replica(scene, req.intrinsics_file), detect=is_replica, order=46
)
