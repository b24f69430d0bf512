"""nerfstudio / instant-ngp ``transforms.json``.

Each entry of ``frames`` has ``file_path`` and a camera-to-world ``transform_matrix`` with OpenGL
camera axes (x right, y up, z backward), converted here to OpenCV: ``T @ diag(1, -1, -1, 1)``.
Intrinsics ``fl_x, fl_y, cx, cy, w, h`` sit at the top level or per frame (per-frame values win);
``camera_angle_x`` alone is accepted (fx = fy from it). ``depth_file_path`` is used when present.
Distortion as ``ns-process-data`` writes it (``camera_model`` OPENCV with ``k1, k2, p1, p2``, or
OPENCV_FISHEYE with ``k1..k4``; ``k3``/``k4`` with OPENCV: FULL_OPENCV) is undistorted to PINHOLE
like a COLMAP input: a COLMAP model of the frames is written into ``undistort_dir`` and
pycolmap's undistorter writes the PINHOLE images beside it (``tagmap.readers.colmap_model``).
Distorted depth images are refused (they would need the same warp). ``file_path`` and
``depth_file_path`` must stay inside the scene folder (its fingerprint must cover every input).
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
from tagmap.readers.common import image_size, input_description, opengl_to_opencv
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
    return Intrinsics(fx, fy, cx, cy, int(w), int(h))


def _distortion(entry: dict, top: dict, src: Path) -> tuple[str, list[float]] | None:
    """(COLMAP camera model, its distortion parameters) of a frame, or None when undistorted."""

    def get(k: str) -> float:
        v = entry.get(k, top.get(k))
        try:
            return float(v or 0.0)
        except (TypeError, ValueError):
            raise InputError(f"{src}: distortion {k}={str(v)[:40]!r} is not a number; fix the file") from None

    coeffs = {k: get(k) for k in DISTORTION_KEYS}
    if not all(math.isfinite(v) for v in coeffs.values()):
        raise InputError(f"{src}: a distortion coefficient is not finite; fix the file")
    if all(abs(v) <= 1e-12 for v in coeffs.values()):
        return None
    model = str(entry.get("camera_model", top.get("camera_model", "OPENCV"))).upper()
    if model == "OPENCV_FISHEYE":
        return model, [coeffs["k1"], coeffs["k2"], coeffs["k3"], coeffs["k4"]]
    if model not in ("OPENCV", "PERSPECTIVE"):
        raise InputError(
            f"{src}: camera_model {model!r} with distortion is not supported; use OPENCV or OPENCV_FISHEYE"
        )
    if abs(coeffs["k3"]) > 1e-12 or abs(coeffs["k4"]) > 1e-12:
        return "FULL_OPENCV", [
            coeffs["k1"],
            coeffs["k2"],
            coeffs["p1"],
            coeffs["p2"],
            coeffs["k3"],
            coeffs["k4"],
            0.0,
            0.0,
        ]
    return "OPENCV", [coeffs["k1"], coeffs["k2"], coeffs["p1"], coeffs["p2"]]


def _undistort(frames: list[Frame], distortion: dict[str, tuple[str, list[float]]], scene: Path, src: Path,
               out_dir: Path) -> list[Frame]:  # fmt: skip
    """PINHOLE copies of the distorted frames (pycolmap, as for COLMAP input); poses unchanged."""
    import pycolmap

    from tagmap.ingest import RIGID_TOLERANCE, orthonormalize_pose
    from tagmap.readers.colmap_model import cam_to_world, pinhole_intrinsics, read_reconstruction, undistort_model
    from tagmap.viewpoints import check_rigid

    rec = pycolmap.Reconstruction()
    cameras: dict[tuple, int] = {}
    names: dict[str, Frame] = {}
    rigid: dict[str, np.ndarray] = {}
    for i, f in enumerate(frames):
        k = f.intrinsics
        assert k is not None and f.T_world_cam is not None
        model, coeffs = distortion.get(f.frame_id, ("PINHOLE", []))
        key = (model, k.width, k.height, k.fx, k.fy, k.cx, k.cy, *coeffs)
        if key not in cameras:
            cameras[key] = len(cameras) + 1
            params = [k.fx, k.fy, k.cx, k.cy, *coeffs]
            cam = pycolmap.Camera(model=model, width=k.width, height=k.height, params=params, camera_id=cameras[key])
            rec.add_camera_with_trivial_rig(cam)
        name = Path(f.image_path).relative_to(scene).as_posix()
        names[name] = f
        image = pycolmap.Image(name=name, camera_id=cameras[key], image_id=i + 1)
        # trackers write slightly non-orthonormal rotations (ns-process-data keeps COLMAP's floats; 7-Scenes'
        # KinectFusion poses are off by up to 5e-4): COLMAP stores the nearest rotation, so compare with that one
        reason = check_rigid(f.T_world_cam, tol=RIGID_TOLERANCE)
        if reason is not None:
            raise InputError(f"{src}: {reason} (frame {f.frame_id}); fix its transform_matrix")
        rigid[f.frame_id] = orthonormalize_pose(f.T_world_cam)
        T = np.linalg.inv(rigid[f.frame_id])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    model_dir = out_dir / "distorted_model"
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(model_dir))
    undistorted = read_reconstruction(undistort_model(model_dir, scene, out_dir))
    out = []
    for im in undistorted.images.values():
        f = names[im.name]
        pose = cam_to_world(im)
        scale = 1.0 + float(np.abs(rigid[f.frame_id][:3, 3]).max())  # float32-safe for far-out cameras
        if not np.allclose(pose, rigid[f.frame_id], atol=1e-6 * scale):  # the undistorter keeps the poses
            raise InputError(f"{src}: undistortion moved frame {f.frame_id}'s camera; report this")
        out.append(
            Frame(
                f.frame_id,
                str(out_dir / "images" / im.name),
                f.depth_path,
                f.labels_path,
                f.T_world_cam,
                pinhole_intrinsics(undistorted.cameras[im.camera_id]),
            )  # fmt: skip
        )
    order = {f.frame_id: i for i, f in enumerate(frames)}
    return sorted(out, key=lambda fr: order[fr.frame_id])


def read_nerfstudio(
    scene_dir: str | Path,
    transforms_file: str = "transforms.json",
    depth_scale: float | None = None,
    undistort_dir: str | Path | None = None,
) -> FrameTable:
    """``undistort_dir``: where distorted frames are undistorted (default: a fresh private folder)."""
    from tagmap.readers.common import inside_folder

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
    distortion: dict[str, tuple[str, list[float]]] = {}
    has_depth = False
    outside = "copy the files into the scene folder and list them relative to it"
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or "file_path" not in entry or "transform_matrix" not in entry:
            raise InputError(f"{src}: frame {i} lacks file_path or transform_matrix; fix the entry")
        image = inside_folder(scene, str(entry["file_path"]), f"{src}: frame {i} file_path", outside)
        if image.suffix == "" and not image.exists():  # NeRF synthetic style: no extension
            image = next((image.with_suffix(s) for s in (".png", ".jpg") if image.with_suffix(s).exists()), image)
        try:
            T_gl = np.asarray(entry["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(
                f"{src}: frame {i} transform_matrix is not a 4x4 matrix of numbers; fix the entry"
            ) from None
        if T_gl.shape == (3, 4):
            T_gl = np.vstack([T_gl, [0, 0, 0, 1.0]])
        if T_gl.shape != (4, 4):
            raise InputError(f"{src}: frame {i} transform_matrix has shape {T_gl.shape}; expected 4x4")
        depth = entry.get("depth_file_path")
        has_depth |= depth is not None
        depth_path = inside_folder(scene, str(depth), f"{src}: frame {i} depth_file_path", outside) if depth else None
        frames.append(
            Frame(
                frame_id=Path(entry["file_path"]).stem,
                image_path=str(image),
                depth_path=str(depth_path) if depth_path else None,
                T_world_cam=opengl_to_opencv(T_gl),
                intrinsics=_intrinsics(entry, doc, image, src),
            )
        )
        d = _distortion(entry, doc, src)
        if d is not None:
            if depth:
                raise InputError(
                    f"{src}: frame {i} has distortion {d[0]} and a depth image; undistort the depth as well, or give "
                    "undistorted frames"
                )
            distortion[frames[-1].frame_id] = d
    if len({f.frame_id for f in frames}) < len(frames):  # same stems in several folders: keep the path
        for f, entry in zip(frames, entries):
            f.frame_id = Path(entry["file_path"]).with_suffix("").as_posix().lstrip("./")
    extra: dict = {
        "transforms": str(src),
        "input": input_description(
            "nerfstudio",
            f"{transforms_file} (OpenGL axes)",
            transforms_file + (" (undistorted to PINHOLE)" if distortion else ""),
            "depth_file_path" if has_depth else "none",
        ),
    }
    if distortion:
        from tagmap.readers.colmap_model import private_undistort_dir

        for f in frames:  # checked before pycolmap reads them
            if not Path(f.image_path).is_file():
                raise InputError(f"{f.image_path}: image not found (listed in {src}); restore it or fix the entry")
        out = Path(undistort_dir) if undistort_dir is not None else private_undistort_dir()
        frames = _undistort(frames, distortion, scene, src, out)
        extra.update(
            undistorted_from=sorted({m for m, _ in distortion.values()}), undistorted_images=str(out / "images")
        )
    if depth_scale is None and has_depth:
        factor = doc.get("depth_unit_scale_factor")
        depth_scale = 1.0 / float(factor) if factor else 1000.0
    return FrameTable(
        frames=frames,
        source_format="nerfstudio",
        depth_scale=depth_scale,
        pose_convention="camera_to_world OpenGL (nerfstudio transform_matrix), converted to OpenCV",
        scene_dir=str(scene),
        extra=extra,
    )


READER = Reader(
    "nerfstudio",
    read=lambda scene, req: read_nerfstudio(scene, depth_scale=req.depth_scale, undistort_dir=req.undistort_dir),
    detect=lambda scene: (scene / "transforms.json").is_file(),
    order=20,
)
