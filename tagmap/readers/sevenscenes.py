"""7-Scenes-style RGB-D folders.

Layout: ``frame-XXXXXX.color.(jpg|png)``, ``frame-XXXXXX.depth.png`` (uint16 millimetres, 0 =
invalid) and ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, OpenCV axes, metres), either in the
scene folder itself, in ``frames/``, or in ``seq-*`` folders; ``camera-intrinsics.txt`` (3x3 K)
beside them or in the scene folder (default: the nominal 7-Scenes K = 585/320/240 at 640x480).
A pose file is optional per frame; ``pose_convention="world_to_camera"`` inverts them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import image_size, input_description, natural_key, read_intrinsics_file
from tagmap.viewpoints import Intrinsics

NOMINAL_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
COLOR_GLOBS = ("frame-*.color.jpg", "frame-*.color.png")


def _color_files(folder: Path) -> list[Path]:
    files: list[Path] = []
    for pattern in COLOR_GLOBS:
        files.extend(folder.glob(pattern))
    return files


def find_frames_dir(scene_dir: Path) -> list[Path] | None:
    """The folders holding ``frame-*.color.*`` files, or None if there are none."""
    candidates = [scene_dir, scene_dir / "frames", *sorted(scene_dir.glob("seq-*"), key=lambda p: natural_key(p.name))]
    found = [d for d in candidates if d.is_dir() and _color_files(d)]
    return found or None


def read_pose_file(path: Path) -> np.ndarray:
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except Exception as e:
        raise InputError(f"{path}: unreadable pose file ({e}); it must hold a 4x4 matrix") from None
    if T.shape != (4, 4):
        raise InputError(f"{path}: pose file holds shape {T.shape}, expected a 4x4 camera-to-world matrix")
    return T


def read_sevenscenes(scene_dir: str | Path, pose_convention: str | None = None) -> FrameTable:
    scene = Path(scene_dir).resolve()
    dirs = find_frames_dir(scene)
    if dirs is None:
        raise InputError(f"{scene}: no frame-*.color.jpg files; not a 7-Scenes-style folder")
    convention = pose_convention or "camera_to_world"
    if convention not in ("camera_to_world", "world_to_camera"):
        raise InputError(
            f"pose convention {convention!r} is not valid for 7-Scenes; use camera_to_world or world_to_camera"
        )
    frames: list[Frame] = []
    k_files = []
    multi = len(dirs) > 1
    for folder in dirs:
        k_file = next(
            (p for p in (folder / "camera-intrinsics.txt", scene / "camera-intrinsics.txt") if p.is_file()), None
        )
        colors = sorted(_color_files(folder), key=lambda p: natural_key(p.name))
        k_files.append(k_file)
        # One camera per folder: K from the file, image size from the first colour image.
        intr = read_intrinsics_file(k_file, *image_size(colors[0])) if k_file is not None else NOMINAL_INTRINSICS
        for color in colors:
            stem = color.name.split(".color.")[0]  # frame-000123
            depth = folder / f"{stem}.depth.png"
            pose_path = folder / f"{stem}.pose.txt"
            T = read_pose_file(pose_path) if pose_path.is_file() else None
            if T is not None and convention == "world_to_camera" and np.all(np.isfinite(T)):
                T = np.linalg.inv(T)
            frame_id = f"{folder.name}/{stem}" if multi else stem
            frames.append(
                Frame(
                    frame_id=frame_id,
                    image_path=str(color),
                    depth_path=str(depth) if depth.is_file() else None,
                    T_world_cam=T,
                    intrinsics=intr,
                )
            )
    return FrameTable(
        frames=frames,
        source_format="7scenes",
        depth_scale=1000.0,
        pose_convention=f"{convention} OpenCV (7-Scenes pose.txt)",
        scene_dir=str(scene),
        extra={
            "frame_dirs": [str(d) for d in dirs],
            "input": input_description(
                "7-Scenes",
                "frame-*.pose.txt" if any(f.T_world_cam is not None for f in frames) else "SfM",
                "camera-intrinsics.txt" if any(k_files) else "nominal 7-Scenes K (585, 320, 240)",
                "frame-*.depth.png mm" if any(f.depth_path for f in frames) else "none",
            ),
        },
    )


READER = Reader(
    "7scenes",
    read=lambda scene, req: read_sevenscenes(scene, pose_convention=req.pose_convention),
    detect=lambda scene: find_frames_dir(scene) is not None,
    order=40,
)
