"""Stray Scanner (iPhone / iPad LiDAR) exports: ``rgb.mp4``, ``depth/``, ``confidence/``,
``odometry.csv``, ``camera_matrix.csv``.

Layout (strayrobots/scanner ``docs/format.md``): ``rgb.mp4`` (HEVC video of the camera, one
video frame per ``odometry.csv`` row), ``depth/000000.png ...`` (16-bit PNG, millimetres,
256x192), ``confidence/000000.png ...`` (0, 1, 2: higher is more confident), ``odometry.csv``
(a header, then ``timestamp, frame, x, y, z, qx, qy, qz, qw`` and, in newer versions, per-frame
``fx, fy, cx, cy``) and ``camera_matrix.csv`` (3x3 K of the video frames, from the last frame).

Poses: camera-to-world in ARKit's world frame (metres, gravity-aligned, +y up: the world up is
recorded as +y). ARKit's camera has OpenGL axes (x right, y up, z backward), but the app's
``OdometryEncoder`` writes ``q_WA * q_AC`` with ``q_AC`` a half turn about x, i.e. the pose of
the OpenCV camera (x right, y down, z forward): the quaternion is used as it stands, with no
further flip. Rows of NaN poses (the app's ``low-res depth`` mode has no tracking) leave the
poses to SfM when every row is NaN, and are dropped otherwise.

Frames: the video is decoded with PyAV (``av``) and the selected frames (``stride``,
``max_frames``, applied here so unused frames are never written) are saved as JPEG (quality 95)
into ``work_dir`` (the pipeline: the ingest stage folder; standalone, a private temporary
folder). Depth pixels whose confidence is below ``CONFIDENCE_MIN`` (1, as StrayVisualizer's
default) are set invalid in copies written beside them; without ``confidence/`` depth is used as
is. Intrinsics: the row's ``fx fy cx cy`` when present, else ``camera_matrix.csv``; depth
images of the same aspect ratio get them scaled (docs/conventions.md).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import DroppedFrame, Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import input_description, pose_from_quaternion, read_matrix_file
from tagmap.viewpoints import Intrinsics

LAYOUT = "Stray Scanner"
CONFIDENCE_MIN = 1
JPEG_QUALITY = 95
Y_UP = [0.0, 1.0, 0.0]
POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def is_stray(scene: Path) -> bool:
    return (scene / "rgb.mp4").is_file() and (scene / "odometry.csv").is_file()


def read_odometry(path: Path) -> list[dict[str, float]]:
    """Rows of ``odometry.csv`` as dicts of floats (``frame`` = the row's frame number)."""
    with open(path, newline="") as fh:
        rows = [[c.strip() for c in r] for r in csv.reader(fh) if any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path}: empty; a Stray Scanner export lists one pose per frame")
    header = [h.lower() for h in rows[0]]
    if all(c in header for c in POSE_COLUMNS):
        body = rows[1:]
    elif len(rows[0]) == 7:  # the first app versions: x, y, z, qx, qy, qz, qw without a header
        header, body = list(POSE_COLUMNS), rows
    else:
        raise InputError(f"{path}: no header naming x, y, z, qx, qy, qz, qw; not a Stray Scanner odometry file")
    out: list[dict[str, float]] = []
    for number, row in enumerate(body, 2 if body is not rows else 1):
        values: dict[str, float] = {}
        for name, cell in zip(header, row):
            try:
                values[name] = float(cell) if cell else math.nan
            except ValueError:
                raise InputError(f"{path}: line {number}, {name} = {cell[:20]!r} is not a number") from None
        if any(c not in values for c in POSE_COLUMNS):
            raise InputError(f"{path}: line {number} has {len(row)} values for {len(header)} columns; fix the line")
        values.setdefault("frame", float(len(out)))
        out.append(values)
    return out


def _row_intrinsics(row: dict[str, float], default: Intrinsics) -> Intrinsics:
    fx, fy, cx, cy = (row.get(k, math.nan) for k in ("fx", "fy", "cx", "cy"))
    if all(math.isfinite(v) for v in (fx, fy, cx, cy)) and fx > 0 and fy > 0:
        return Intrinsics(fx, fy, cx, cy, default.width, default.height)
    return default


def decode_frames(video: Path, wanted: set[int], out_dir: Path) -> dict[int, tuple[Path, int, int]]:
    """Save the video frames numbered in ``wanted`` as JPEG; frame number -> (path, width, height)."""
    import av

    out_dir.mkdir(parents=True, exist_ok=True)
    saved: dict[int, tuple[Path, int, int]] = {}
    last = max(wanted) if wanted else -1
    try:
        with av.open(str(video)) as container:
            for index, frame in enumerate(container.decode(video=0)):
                if index > last:
                    break
                if index in wanted:
                    path = out_dir / f"{index:06d}.jpg"
                    image = frame.to_image()
                    image.save(path, quality=JPEG_QUALITY)
                    saved[index] = (path, image.width, image.height)
    except av.error.FFmpegError as exc:
        raise InputError(f"{video}: cannot decode the video ({exc}); re-export the recording") from None
    return saved


def _masked_depth(depth: Path, confidence: Path, out_dir: Path) -> Path:
    from PIL import Image

    from tagmap.scenes.scene_folder import write_uint16_png

    d = np.array(Image.open(depth))
    c = np.array(Image.open(confidence))
    if c.shape != d.shape:
        raise InputError(f"{confidence}: {c.shape[1]}x{c.shape[0]} but its depth is {d.shape[1]}x{d.shape[0]}")
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / depth.name
    write_uint16_png(out, np.where(c >= CONFIDENCE_MIN, d, 0).astype(np.uint16))
    return out


def read_stray(
    scene_dir: str | Path, work_dir: str | Path | None = None, stride: int = 1, max_frames: int | None = None
) -> FrameTable:
    scene = Path(scene_dir).resolve()
    rows = read_odometry(scene / "odometry.csv")
    selected = rows[:: max(1, int(stride))]
    if max_frames is not None:
        selected = selected[: int(max_frames)]
    if work_dir is None:
        from tagmap.readers.colmap_model import private_undistort_dir

        work_dir = private_undistort_dir()
    work = Path(work_dir)
    numbers = [int(r["frame"]) for r in selected]
    decoded = decode_frames(scene / "rgb.mp4", set(numbers), work / "rgb")
    if not decoded:
        raise InputError(f"{scene / 'rgb.mp4'}: no video frame for the rows of odometry.csv; re-export the recording")
    first = decoded[min(decoded)]
    k_file = scene / "camera_matrix.csv"
    default = None
    if k_file.is_file():
        K = read_matrix_file(k_file, (3, 3), "Stray Scanner camera matrix (3x3)")
        default = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), first[1], first[2])
    all_nan = all(not all(math.isfinite(r[c]) for c in POSE_COLUMNS) for r in rows)
    frames, dropped = [], []
    for row, number in zip(selected, numbers, strict=True):
        fid = f"{number:06d}"
        if number not in decoded:
            dropped.append(DroppedFrame(fid, str(scene / "rgb.mp4"), f"rgb.mp4 has no frame {number}"))
            continue
        path, w, h = decoded[number]
        intr = _row_intrinsics(row, default or Intrinsics(math.nan, math.nan, math.nan, math.nan, w, h))
        if not math.isfinite(intr.fx):
            raise InputError(f"{k_file}: missing and odometry.csv has no fx, fy, cx, cy; re-export the recording")
        pose = None
        if not all_nan:
            if not all(math.isfinite(row[c]) for c in POSE_COLUMNS):
                dropped.append(DroppedFrame(fid, str(scene / "odometry.csv"), "no pose (NaN) in odometry.csv"))
                continue
            pose = pose_from_quaternion([row["x"], row["y"], row["z"]], [row[c] for c in ("qx", "qy", "qz", "qw")])
        depth = scene / "depth" / f"{fid}.png"
        confidence = scene / "confidence" / f"{fid}.png"
        depth_path = None
        if depth.is_file():
            depth_path = _masked_depth(depth, confidence, work / "depth") if confidence.is_file() else depth
        frames.append(Frame(fid, str(path), None if depth_path is None else str(depth_path), T_world_cam=pose,
                            intrinsics=intr))  # fmt: skip
    with_depth = sum(f.depth_path is not None for f in frames)
    if 0 < with_depth < len(frames):
        missing = next(f for f in frames if f.depth_path is None)
        raise InputError(f"{scene / 'depth'}: no {missing.frame_id}.png for video frame {missing.frame_id}")
    conf = (scene / "confidence").is_dir() and any((scene / "confidence").iterdir())
    return FrameTable(
        frames=frames,
        source_format="stray",
        depth_scale=1000.0 if with_depth else None,
        pose_convention=None if all_nan else "camera_to_world OpenCV (Stray odometry.csv: ARKit pose x q_AC)",
        world_up=None if all_nan else list(Y_UP),
        scene_dir=str(scene),
        dropped=dropped,
        extra={
            "input": input_description(
                LAYOUT,
                "SfM (odometry.csv has no poses)" if all_nan else "odometry.csv",
                "odometry.csv fx fy cx cy" if "fx" in rows[0] else "camera_matrix.csv",
                ("depth/ mm" + (f", confidence >= {CONFIDENCE_MIN}" if conf else "")) if with_depth else "none",
                images=f"rgb.mp4 ({len(decoded)} frames decoded)",
            ),
            "pose_file": str(scene / "odometry.csv"),
            "world_up_source": None if all_nan else "ARKit (gravity, +y up)",
            "selection_applied": True,
            "decoded_dir": str(work / "rgb"),
        },
    )


READER = Reader(
    "stray",
    read=lambda scene, req: read_stray(scene, req.work_dir, req.stride, req.max_frames),
    detect=is_stray,
    order=38,
)
