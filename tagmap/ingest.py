"""Ingest: any supported input folder -> one validated canonical ``FrameTable``.

``ingest_scene`` detects the format (or takes ``input_format``), reads it with the matching reader
(``tagmap.readers``), selects frames (``stride``, ``max_frames``), then validates every frame up
front so a bad input stops the run before any work is spent, with one line naming the file and
the fix:

- the folder is missing or holds nothing usable;
- an image is unreadable or truncated (fully decoded, not just its header);
- a depth image is unreadable, all zeros, or of another aspect ratio than its image (the same
  aspect ratio at another size is accepted: consumers scale the intrinsics to the depth size);
- a pose has NaN/inf or is not rigid (``tagmap.viewpoints.check_rigid``);
- a labels image is unreadable or of another size than its image;
- a COLMAP model has no registered images (raised by the reader).

With ``skip_bad_frames`` a bad frame is dropped instead and its reason recorded in
``FrameTable.dropped``. No Luigi here: the pipeline's ingest task calls this and writes the
table with ``tagmap.frames.write_frame_table``.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from tagmap.depth import default_depth_scale, load_depth_m
from tagmap.errors import InputError
from tagmap.frames import DroppedFrame, Frame, FrameTable
from tagmap.imaging import load_rgb
from tagmap.readers import POSE_CONVENTIONS, ReadRequest, detect_format, get_reader
from tagmap.readers.common import parse_up
from tagmap.viewpoints import check_rigid

# Real trackers store slightly non-orthonormal rotations (7-Scenes KinectFusion: |R R^T - I| up to
# 5e-4), so the rigidity check is loose and accepted poses are re-orthonormalised (nearest
# rotation, SVD); a scale or shear beyond this tolerance is an error.
RIGID_TOLERANCE = 1e-2
CHECK_THREADS = 4  # frames validated (decoded) at once


def orthonormalize_pose(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform: rotation projected onto SO(3) by SVD, translation kept."""
    T = np.array(T, dtype=np.float64).reshape(4, 4)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:  # cannot happen after check_rigid; kept for safety
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, T[:3, 3]
    return out


class _BadFrame(Exception):
    """A frame-level problem: the file it concerns and the one-line message."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(message)
        self.path = path
        self.message = message


def _check_image(frame: Frame) -> tuple[int, int]:
    path = frame.image_path
    if not Path(path).is_file():
        raise _BadFrame(path, f"{path}: image not found; restore the file or remove it from the input")
    try:
        rgb = load_rgb(path)
    except InputError as e:
        raise _BadFrame(path, str(e)) from None
    except Exception as e:
        raise _BadFrame(
            path, f"{path}: unreadable or truncated image ({type(e).__name__}: {e}); replace or remove the file"
        ) from None
    h, w = rgb.shape[:2]
    return w, h


def _same_aspect(w1: int, h1: int, w2: int, h2: int, tol: float = 0.01) -> bool:
    return abs(w1 / h1 - w2 / h2) <= tol * (w1 / h1)


def _check_frame(frame: Frame, table: FrameTable) -> Frame:
    """Validate one frame; returns it (intrinsics scaled to the decoded image size if needed)."""
    w, h = _check_image(frame)
    intr = frame.intrinsics
    if intr is not None and (intr.width, intr.height) != (w, h):
        if not _same_aspect(w, h, intr.width, intr.height):
            raise _BadFrame(
                frame.image_path,
                f"{frame.image_path}: image is {w}x{h} but its intrinsics are for "
                f"{intr.width}x{intr.height} (other aspect ratio); fix the intrinsics or the image",
            )
        intr = intr.scaled(w, h)
    if frame.depth_path is not None:
        dpath = frame.depth_path
        if not Path(dpath).is_file():
            raise _BadFrame(dpath, f"{dpath}: depth image not found; restore it or remove the depth folder")
        try:
            depth = load_depth_m(dpath, table.depth_scale, table.depth_max_m)
        except InputError as e:
            raise _BadFrame(dpath, str(e)) from None
        dh, dw = depth.shape
        if not _same_aspect(w, h, dw, dh):
            raise _BadFrame(
                dpath,
                f"{dpath}: depth is {dw}x{dh} but the image is {w}x{h} (other aspect ratio); "
                "register the depth to the colour image",
            )
        if not np.any(depth > 0):
            raise _BadFrame(
                dpath, f"{dpath}: depth image is all zeros (no valid depth); replace it or use --skip-bad-frames"
            )
    if frame.labels_path is not None:
        lpath = frame.labels_path
        try:
            with Image.open(lpath) as im:
                im.load()
                lsize = im.size
        except Exception as e:
            raise _BadFrame(
                lpath, f"{lpath}: unreadable labels image ({type(e).__name__}); rewrite it as a 16-bit PNG"
            ) from None
        if lsize != (w, h):
            raise _BadFrame(
                lpath,
                f"{lpath}: labels are {lsize[0]}x{lsize[1]} but the image is {w}x{h}; render labels at the image size",
            )
    if intr is not frame.intrinsics:
        frame = Frame(frame.frame_id, frame.image_path, frame.depth_path, frame.labels_path, frame.T_world_cam, intr)
    return frame


def _pose_file_of(table: FrameTable, frame: Frame) -> str:
    """The file a frame's pose came from, for messages."""
    if table.extra.get("pose_file_pattern"):
        return str(table.extra["pose_file_pattern"]).format(frame_id=frame.frame_id)
    if table.extra.get("pose_file"):
        return str(table.extra["pose_file"])
    if table.source_format == "7scenes":
        p = Path(frame.image_path)
        return str(p.with_name(p.name.split(".color.")[0] + ".pose.txt"))
    if table.source_format == "nerfstudio":
        return table.extra.get("transforms", frame.image_path)
    if table.source_format == "scene_folder":
        return str(Path(table.scene_dir or ".") / "cameras.json")
    if table.source_format == "colmap":
        return table.extra.get("colmap_model", frame.image_path)
    return frame.image_path


def ingest_scene(
    scene_dir: str | Path,
    input_format: str = "auto",
    depth_scale: float | None = None,
    depth_max_m: float | None = None,
    pose_convention: str | None = None,
    intrinsics_file: str | Path | None = None,
    skip_bad_frames: bool = False,
    max_frames: int | None = None,
    stride: int = 1,
    images_dir: str | Path | None = None,
    up: str | None = None,
    *,
    undistort_dir: str | Path | None = None,
    work_dir: str | Path | None = None,
    ignore_poses: bool = False,
    progress: bool = True,
) -> FrameTable:
    """Read and validate a scene folder into the canonical frame table.

    input_format:    "auto" or the name of a registered reader (``tagmap.readers.reader_names()``).
    depth_scale:     stored depth units per metre (default: the format's own, 1000 for mm PNG).
    depth_max_m:     depths beyond this are invalid (recorded; applied wherever depth is read).
    pose_convention: "camera_to_world" / "world_to_camera" for 7-Scenes-style pose files.
    intrinsics_file: pinhole intrinsics for an image folder (else SfM estimates them).
    skip_bad_frames: drop bad frames with their reason instead of stopping.
    max_frames, stride: take every ``stride``-th frame, then at most ``max_frames`` of them.
    images_dir:      image folder of a COLMAP model when it is not ``images/`` beside ``sparse/``
                     (relative to the scene folder and inside it: the fingerprint covers it).
    up:              the world's up direction (``x,y,z`` or ``+z``); overrides the input's.
    undistort_dir:   where non-pinhole COLMAP / nerfstudio frames are undistorted (the pipeline:
                     its ingest stage folder; default a fresh private temporary folder).
    work_dir:        where a reader writes derived files (Stray Scanner's decoded video frames;
                     the pipeline: its ingest stage folder; default a private temporary folder).
    ignore_poses:    drop given poses (e.g. to run SfM on an RGB-D sequence and compare).

    The table's ``extra["input"]`` says which layout was read and where poses, intrinsics and
    depth came from (``tagmap.readers.common.describe_input`` makes the build log's line of it).
    """
    scene = Path(scene_dir).expanduser().resolve()
    if not scene.exists():
        raise InputError(f"{scene}: scene folder not found; check the --scene-dir path")
    if not scene.is_dir():
        raise InputError(f"{scene}: not a folder; --scene-dir must name the scene folder")
    if not any(p for p in scene.iterdir() if not p.name.startswith(".")):
        raise InputError(f"{scene}: scene folder is empty; put images (or an RGB-D / COLMAP / nerfstudio scene) in it")
    detected = input_format == "auto"
    reader = get_reader(detect_format(scene) if detected else input_format)
    input_format = reader.name
    if pose_convention is not None and pose_convention not in POSE_CONVENTIONS:
        raise InputError(f"pose convention {pose_convention!r} is unknown; use one of {', '.join(POSE_CONVENTIONS)}")
    if stride < 1:
        raise InputError(f"stride must be >= 1 (got {stride})")
    if depth_max_m is not None and not depth_max_m > 0:
        raise InputError(f"depth_max_m must be positive (got {depth_max_m})")

    if images_dir is not None:
        from tagmap.readers.common import inside_folder

        images_dir = inside_folder(
            scene, str(images_dir), "--images-dir", "give a folder inside the scene folder, relative to it"
        )
        if not images_dir.is_dir():
            raise InputError(f"--images-dir {images_dir}: not a folder; give the folder that holds the model's images")
    world_up = parse_up(up)
    request = ReadRequest(
        depth_scale, pose_convention, intrinsics_file, undistort_dir, images_dir, work_dir, stride, max_frames
    )
    table = reader.read(scene, request)
    info = dict(table.extra.get("input") or {"layout": input_format})
    info.update(reader=input_format, detected=detected)
    table.extra["input"] = info
    if world_up is not None:
        table.world_up = world_up
        table.extra["world_up_source"] = "--up"
    elif table.world_up is not None:
        table.extra.setdefault("world_up_source", f"input ({input_format})")
    if depth_scale is not None:
        table.depth_scale = float(depth_scale)
    if table.depth_scale is None and any(f.depth_path for f in table.frames):
        # float depth images are metres, integer ones millimetres, unless --depth-scale says otherwise
        table.depth_scale = default_depth_scale(next(f.depth_path for f in table.frames if f.depth_path))
    table.depth_max_m = depth_max_m
    frames = table.frames
    if not table.extra.get("selection_applied"):  # else the reader selected (it decodes only those)
        frames = frames[::stride]
        if max_frames is not None:
            frames = frames[: int(max_frames)]
    if ignore_poses:
        frames = [Frame(f.frame_id, f.image_path, f.depth_path, f.labels_path, None, f.intrinsics) for f in frames]
        table.extra["poses_ignored"] = True
    if not frames:
        raise InputError(
            f"{scene}: no frames to ingest ({input_format}); check the folder contents, --stride and --max-frames"
        )

    kept: list[Frame] = []
    dropped: list[DroppedFrame] = list(table.dropped)

    def checked(frame: Frame) -> Frame | _BadFrame:
        try:
            if frame.T_world_cam is not None:
                reason = check_rigid(frame.T_world_cam, tol=RIGID_TOLERANCE)
                if reason is not None:
                    where = _pose_file_of(table, frame)
                    raise _BadFrame(
                        where, f"{where}: {reason} (frame {frame.frame_id}); fix the pose or use --skip-bad-frames"
                    )
                frame.T_world_cam = orthonormalize_pose(frame.T_world_cam)
            return _check_frame(frame, table)
        except _BadFrame as bad:
            return bad

    # images decode in threads (PIL releases the GIL), a few at a time; results in frame order
    pool = ThreadPoolExecutor(max_workers=CHECK_THREADS)
    try:
        results = pool.map(checked, frames)
        desc = "ingest: checking frames"
        bar = tqdm(results, total=len(frames), desc=desc, unit="frame", disable=not progress, leave=False)
        for frame, result in zip(frames, bar):
            if isinstance(result, Frame):
                kept.append(result)
            elif not skip_bad_frames:
                raise InputError(result.message) from None
            else:
                dropped.append(DroppedFrame(frame.frame_id, result.path, result.message))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # a bad frame stops the rest at once
    if not kept:
        raise InputError(f"{scene}: every frame was bad (first: {dropped[0].reason})")
    with_pose = [f.T_world_cam is not None for f in kept]
    if any(with_pose) and not all(with_pose):
        missing = kept[with_pose.index(False)]
        if not skip_bad_frames:
            raise InputError(
                f"{_pose_file_of(table, missing)}: no pose for frame {missing.frame_id} while other frames have one; "
                "add the pose or use --skip-bad-frames"
            )
        dropped.extend(
            DroppedFrame(f.frame_id, _pose_file_of(table, f), "no pose while other frames have one")
            for f in kept
            if f.T_world_cam is None
        )
        kept = [f for f in kept if f.T_world_cam is not None]
    table.frames = kept
    table.dropped = dropped
    table.extra.update({"stride": stride, "max_frames": max_frames})
    return table
