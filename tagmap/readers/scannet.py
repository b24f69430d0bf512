"""ScanNet scenes: the SensReader export and mmdetection3d's ``posed_images`` folder.

**SensReader export** (ScanNet's ``SensReader/python/reader.py`` with ``--export_color_images
--export_depth_images --export_poses --export_intrinsics``): ``color/N.jpg`` (1296x968),
``depth/N.png`` (640x480 uint16 millimetres), ``pose/N.txt`` (4x4 camera-to-world, OpenCV axes,
metres) and ``intrinsic/intrinsic_color.txt`` (4x4, the colour camera). Depth has its own,
nearly equal aspect ratio; consumers scale the colour intrinsics to it. ScanNet marks frames
whose tracking was lost with ``-inf`` poses: those frames are left out (``dropped``, with the
reason), never refused. When the scene's ``<scene>.txt`` (ScanNet's meta file) is beside the
folders, its ``axisAlignment`` is applied to the poses, as below.

**mmdet3d** (``tools/create_data.py scannet``): ``posed_images/`` with the scene's JPEGs
(directly, or in ``posed_images/<scene>/``) and ``scannet_infos*.pkl``, whose record per scene
holds ``intrinsics`` (4x4), ``extrinsics`` (camera-to-world per image in the *original* ScanNet
frame), ``img_paths`` and ``annos.axis_align_matrix``. The pickle is loaded only through the
allow-listed unpickler (``tagmap.safe_pickle``); anything else in it is refused. Poses are
moved into the axis-aligned frame of mmdet3d's vertices and boxes: ``T = axis_align @ T_orig``
(docs/conventions.md, "ScanNet (mmdet3d)"). A 16-bit PNG of an image's stem beside it is its depth (mm);
the shared sample has none, so the poses stage triangulates points with these poses fixed.

ScanNet's axis-aligned and original frames both have +z up (the alignment turns about z): the
world up is recorded as +z. Intrinsics are taken as given (pixel-index principal point; half a
pixel is not worth more, docs/conventions.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import DroppedFrame, Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import (
    image_size,
    input_description,
    list_images,
    natural_key,
    parse_matrix,
    read_matrix_file,
)
from tagmap.viewpoints import Intrinsics

SENS_LAYOUT = "ScanNet SensReader export"
MMDET3D_LAYOUT = "ScanNet mmdet3d posed_images"
SENS_FOLDERS = ("color", "depth", "pose", "intrinsic")
Z_UP = [0.0, 0.0, 1.0]


def _k_intrinsics(K: np.ndarray, width: int, height: int) -> Intrinsics:
    K = np.asarray(K, dtype=np.float64)
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))


# --- SensReader export ------------------------------------------------------------------------


def is_sens_export(scene: Path) -> bool:
    return all((scene / d).is_dir() for d in SENS_FOLDERS) and bool(list_images(scene / "color"))


def scene_axis_alignment(scene: Path) -> tuple[np.ndarray | None, Path | None]:
    """``axisAlignment`` of ScanNet's ``<scene>.txt`` meta file beside the export, if there is one."""
    for meta in sorted(scene.glob("*.txt")):
        for line in meta.read_text(errors="replace").splitlines():
            key, _, value = line.partition("=")
            if key.strip() == "axisAlignment":
                align = parse_matrix(value, (4, 4))
                if align is None:
                    raise InputError(f"{meta}: axisAlignment is not 16 numbers; fix the scene's meta file")
                return align, meta
    return None, None


def read_sens_export(scene_dir: str | Path) -> FrameTable:
    scene = Path(scene_dir).resolve()
    colors = list_images(scene / "color")
    k_file = scene / "intrinsic" / "intrinsic_color.txt"
    K = read_matrix_file(k_file, (4, 4), "ScanNet colour intrinsics (4x4)")
    intr = _k_intrinsics(K, *image_size(colors[0]))
    align, meta = scene_axis_alignment(scene)
    frames, dropped = [], []
    for color in colors:
        pose_file = scene / "pose" / f"{color.stem}.txt"
        depth = scene / "depth" / f"{color.stem}.png"
        if not pose_file.is_file():
            raise InputError(f"{pose_file}: missing; each colour image of a ScanNet export needs pose/{color.stem}.txt")
        T = read_matrix_file(pose_file, (4, 4), "ScanNet pose (4x4 camera-to-world)")
        if not np.all(np.isfinite(T)):  # ScanNet's mark for lost tracking
            dropped.append(DroppedFrame(color.stem, str(pose_file), f"{pose_file}: invalid pose (-inf: tracking lost)"))
            continue
        if align is not None:
            T = align @ T
        frames.append(
            Frame(color.stem, str(color), str(depth) if depth.is_file() else None, T_world_cam=T, intrinsics=intr)
        )
    if not frames:
        raise InputError(f"{scene / 'pose'}: every pose is invalid (-inf); re-export the scene")
    with_depth = sum(f.depth_path is not None for f in frames)
    if 0 < with_depth < len(frames):
        missing = next(f for f in frames if f.depth_path is None)
        raise InputError(f"{scene / 'depth'}: no {missing.frame_id}.png for color/{Path(missing.image_path).name}")
    poses_from = "pose/*.txt" + (f" with axisAlignment of {meta.name}" if meta is not None else "")
    return FrameTable(
        frames=frames,
        source_format="scannet",
        depth_scale=1000.0 if with_depth else None,
        pose_convention="camera_to_world OpenCV (ScanNet pose/*.txt)" + (", axis-aligned" if align is not None else ""),
        world_up=list(Z_UP),
        scene_dir=str(scene),
        dropped=dropped,
        extra={
            "input": input_description(
                SENS_LAYOUT, poses_from, "intrinsic/intrinsic_color.txt", "depth/ mm" if with_depth else "none"
            ),
            "pose_file_pattern": str(scene / "pose" / "{frame_id}.txt"),
            "world_up_source": "ScanNet (+z up)",
            "axis_align_matrix": None if align is None else align.reshape(16).tolist(),
        },
    )


# --- mmdet3d posed_images ---------------------------------------------------------------------


def _info_pickles(scene: Path) -> list[Path]:
    return sorted(scene.glob("scannet_infos*.pkl"), key=lambda p: natural_key(p.name))


def is_mmdet3d_posed(scene: Path) -> bool:
    return (scene / "posed_images").is_dir() and bool(_info_pickles(scene))


def _image_path(scene: Path, rel: str) -> Path | None:
    """An info's image: as listed under the data root, else directly in ``posed_images/``."""
    from tagmap.readers.common import inside_folder

    listed = inside_folder(scene, str(rel), f"{scene}: img_paths entry", "keep img_paths inside the data folder")
    if listed.is_file():
        return listed
    flat = scene / "posed_images" / Path(str(rel)).name
    return flat if flat.is_file() else None


def _scene_record(scene: Path) -> tuple[dict[str, Any], Path, list[Path]]:
    from tagmap.safe_pickle import load_numpy_pickle

    found: list[tuple[dict[str, Any], Path, list[Path]]] = []
    for pkl in _info_pickles(scene):
        infos = load_numpy_pickle(pkl)
        if not isinstance(infos, list):
            raise InputError(f"{pkl}: not an mmdet3d info list (a list of per-scene dicts); re-create it")
        for info in infos:
            if not isinstance(info, dict) or "img_paths" not in info or "extrinsics" not in info:
                continue
            paths = [_image_path(scene, p) for p in info["img_paths"]]
            present = [p for p in paths if p is not None]
            if paths and len(present) == len(paths):
                found.append((info, pkl, present))
    if not found:
        raise InputError(
            f"{scene}: no scene of {', '.join(p.name for p in _info_pickles(scene))} has its images in posed_images/; "
            "export the posed images (mmdet3d create_data.py scannet) or point --scene-dir at the data root"
        )
    if len(found) > 1:
        raise InputError(
            f"{scene}: {len(found)} scenes of the info pickles have their images here; make a folder with one "
            "scene's posed_images/ and its scannet_infos*.pkl and pass that as --scene-dir"
        )
    return found[0]


def read_mmdet3d_posed(scene_dir: str | Path) -> FrameTable:
    scene = Path(scene_dir).resolve()
    info, pkl, paths = _scene_record(scene)
    try:
        K = np.asarray(info["intrinsics"], dtype=np.float64)
        align = np.asarray(info["annos"]["axis_align_matrix"], dtype=np.float64)
        extrinsics = [np.asarray(T, dtype=np.float64) for T in info["extrinsics"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"{pkl}: the scene's record lacks intrinsics / extrinsics / annos.axis_align_matrix ({exc})"
        ) from None
    if K.shape not in ((4, 4), (3, 3)) or align.shape != (4, 4) or len(extrinsics) != len(paths):
        raise InputError(f"{pkl}: intrinsics {K.shape}, axis_align_matrix {align.shape} or extrinsics do not fit")
    intr = _k_intrinsics(K, *image_size(paths[0]))
    frames = []
    for path, T in zip(paths, extrinsics, strict=True):
        if T.shape != (4, 4):
            raise InputError(f"{pkl}: the extrinsic of {path.name} has shape {T.shape}, expected 4x4")
        depth = path.with_suffix(".png")
        frames.append(
            Frame(path.stem, str(path), str(depth) if depth.is_file() else None, T_world_cam=align @ T, intrinsics=intr)
        )
    with_depth = sum(f.depth_path is not None for f in frames)
    if 0 < with_depth < len(frames):
        missing = next(f for f in frames if f.depth_path is None)
        raise InputError(
            f"{missing.image_path}: no depth {Path(missing.image_path).stem}.png beside it while other images have one"
        )
    return FrameTable(
        frames=frames,
        source_format="scannet_mmdet3d",
        depth_scale=1000.0 if with_depth else None,
        pose_convention="camera_to_world OpenCV (mmdet3d extrinsics), moved by axis_align_matrix",
        world_up=list(Z_UP),
        scene_dir=str(scene),
        extra={
            "input": input_description(
                MMDET3D_LAYOUT,
                f"{pkl.name} extrinsics x axis_align_matrix",
                f"{pkl.name} intrinsics",
                "posed_images/*.png mm" if with_depth else "none (points triangulated with the poses fixed)",
            ),
            "pose_file": str(pkl),
            "world_up_source": "ScanNet (+z up)",
            "axis_align_matrix": align.reshape(16).tolist(),
        },
    )


SENS_READER = Reader("scannet", read=lambda scene, req: read_sens_export(scene), detect=is_sens_export, order=36)
MMDET3D_READER = Reader(
    "scannet_mmdet3d", read=lambda scene, req: read_mmdet3d_posed(scene), detect=is_mmdet3d_posed, order=37
)
