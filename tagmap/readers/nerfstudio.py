"""nerfstudio / instant-ngp ``transforms.json``.

Each entry of ``frames`` has ``file_path`` and a camera-to-world ``transform_matrix`` with OpenGL
camera axes (x right, y up, z backward), converted here to OpenCV: ``T @ diag(1, -1, -1, 1)``.
Intrinsics ``fl_x, fl_y, cx, cy, w, h`` sit at the top level or per frame (per-frame values win);
``camera_angle_x`` alone is accepted (fx = fy from it). ``depth_file_path`` is used when present.
Non-zero distortion (``k1, k2, p1, p2``) is refused: undistort the images first (nerfstudio's own
``ns-process-data`` output is undistorted).
nerfstudio's ``cx, cy`` are taken as is (half a pixel is not worth more, docs/conventions.md).
Depth: ``depth_unit_scale_factor`` (stored value x factor = metres) sets the depth scale, default
millimetres.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import image_size, opengl_to_opencv
from tagmap.viewpoints import Intrinsics

DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _intrinsics(entry: dict, top: dict, image_path: Path, src: Path) -> Intrinsics:
    def get(k: str) -> Any:
        return entry.get(k, top.get(k))

    w, h = get("w"), get("h")
    if w is None or h is None:
        w, h = image_size(image_path)
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        fx = 0.5 * float(w) / math.tan(0.5 * float(get("camera_angle_x")))
    if fy is None and get("camera_angle_y") is not None:
        fy = 0.5 * float(h) / math.tan(0.5 * float(get("camera_angle_y")))
    if fx is None and fy is None:
        raise InputError(f"{src}: no focal length (fl_x/fl_y or camera_angle_x); add the camera intrinsics")
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(get("cx") if get("cx") is not None else float(w) / 2)
    cy = float(get("cy") if get("cy") is not None else float(h) / 2)
    for k in DISTORTION_KEYS:
        if abs(float(get(k) or 0.0)) > 1e-9:
            raise InputError(f"{src}: distortion {k}={get(k)} is not supported; undistort the images and set it to 0")
    return Intrinsics(fx, fy, cx, cy, int(w), int(h))


def read_nerfstudio(
    scene_dir: str | Path, transforms_file: str = "transforms.json", depth_scale: float | None = None
) -> FrameTable:
    scene = Path(scene_dir).resolve()
    src = scene / transforms_file
    try:
        doc = json.loads(src.read_text())
    except FileNotFoundError:
        raise InputError(f"{src}: not found; a nerfstudio scene needs transforms.json") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{src}: not valid JSON ({e}); fix the file") from None
    entries = doc.get("frames")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{src}: no frames listed; add a 'frames' list with file_path and transform_matrix")
    frames = []
    has_depth = False
    for i, entry in enumerate(entries):
        if "file_path" not in entry or "transform_matrix" not in entry:
            raise InputError(f"{src}: frame {i} lacks file_path or transform_matrix; fix the entry")
        image = (scene / entry["file_path"]).resolve()
        if image.suffix == "" and not image.exists():  # NeRF synthetic style: no extension
            image = next((image.with_suffix(s) for s in (".png", ".jpg") if image.with_suffix(s).exists()), image)
        T_gl = np.asarray(entry["transform_matrix"], dtype=np.float64)
        if T_gl.shape == (3, 4):
            T_gl = np.vstack([T_gl, [0, 0, 0, 1.0]])
        if T_gl.shape != (4, 4):
            raise InputError(f"{src}: frame {i} transform_matrix has shape {T_gl.shape}; expected 4x4")
        depth = entry.get("depth_file_path")
        has_depth |= depth is not None
        frames.append(
            Frame(
                frame_id=Path(entry["file_path"]).stem,
                image_path=str(image),
                depth_path=str((scene / depth).resolve()) if depth else None,
                T_world_cam=opengl_to_opencv(T_gl),
                intrinsics=_intrinsics(entry, doc, image, src),
            )
        )
    if len({f.frame_id for f in frames}) < len(frames):  # same stems in several folders: keep the path
        for f, entry in zip(frames, entries):
            f.frame_id = Path(entry["file_path"]).with_suffix("").as_posix().lstrip("./")
    if depth_scale is None and has_depth:
        factor = doc.get("depth_unit_scale_factor")
        depth_scale = 1.0 / float(factor) if factor else 1000.0
    return FrameTable(
        frames=frames,
        source_format="nerfstudio",
        depth_scale=depth_scale,
        pose_convention="camera_to_world OpenGL (nerfstudio transform_matrix), converted to OpenCV",
        scene_dir=str(scene),
        extra={"transforms": str(src)},
    )


READER = Reader(
    "nerfstudio",
    read=lambda scene, req: read_nerfstudio(scene, depth_scale=req.depth_scale),
    detect=lambda scene: (scene / "transforms.json").is_file(),
    order=20,
)
