"""``run_sfm``: the SfM steps in order over one ``PosesOptions``."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tagmap.errors import InputError
from tagmap.frames import FrameTable
from tagmap.readers.colmap_model import cam_to_world
from tagmap.sfm.extract import extract_features, known_cameras
from tagmap.sfm.mapping import incremental_map, needed_registrations, write_model
from tagmap.sfm.match import match_features, matching_plan
from tagmap.sfm.options import PosesOptions
from tagmap.sfm.result import SfmResult, extract_points, reprojection_stats
from tagmap.sfm.scale import metric_scale
from tagmap.sfm.undistort import pinhole_frames

DETERMINISTIC_MAX_IMAGES = 300  # sfm_deterministic auto: a single-threaded mapper up to this many images

# COLMAP's glog threshold while running (0 info, 1 warnings, 2 errors): the tqdm bars show
# progress, so the per-image INFO chatter is off.
COLMAP_LOG_LEVEL = 1


@contextlib.contextmanager
def _colmap_log_level(pycolmap, level: int) -> Iterator[None]:
    """COLMAP's glog threshold set to ``level`` for the duration of a run, then restored."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def mapper_threads(options: PosesOptions, n_images: int) -> int:
    """1 when SfM must be repeatable (``sfm_deterministic``: on, or auto up to
    DETERMINISTIC_MAX_IMAGES images), else all cores (-1)."""
    mode = options.sfm_deterministic
    on = mode == "on" or (mode == "auto" and n_images <= DETERMINISTIC_MAX_IMAGES)
    return 1 if on else -1


def sfm_workspace(frames: FrameTable, work_dir: str | os.PathLike) -> tuple[Path, Path, list[str], dict, Path]:
    """The work folder, the images' common root, their names under it, name -> frame and a fresh
    database path (stale database files removed): what SfM and the triangulation start from."""
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    image_root = Path(os.path.commonpath([str(Path(f.image_path).parent) for f in frames]))
    names = [Path(f.image_path).relative_to(image_root).as_posix() for f in frames]
    database = work / "database.db"
    for stale in (database, work / "database.db-wal", work / "database.db-shm"):
        stale.unlink(missing_ok=True)
    return work, image_root, names, dict(zip(names, frames, strict=True)), database


def run_sfm(
    frames: FrameTable, work_dir: str | os.PathLike, options: PosesOptions | None = None, progress: bool = True
) -> SfmResult:
    """Estimate camera poses (and intrinsics) of ``frames`` with pycolmap, in metres.

    ``options`` (the poses stage's): ``sfm_matching``, ``sfm_camera_mode`` ("auto": one camera
    when the known intrinsics agree, else one per folder, image size and EXIF camera),
    ``sfm_max_image_size``, ``sfm_min_registered`` (a fraction <= 1.0, or a count), ``sfm_seed``
    and ``sfm_deterministic`` (the same images and seed give the same poses), the focal bounds
    ``sfm_min/max_focal_length_ratio``, ``scale`` / ``assume_metric`` / ``camera_height_m``
    (``tagmap.sfm.scale.metric_scale``). When every frame has intrinsics, the camera model is
    fixed to PINHOLE with them. Without depth, ``--scale`` or ``--assume-metric`` the scale is
    estimated from the model's geometry, or refused in one line (``tagmap.sfm.cues``).
    """
    import pycolmap

    options = options or PosesOptions()
    n = len(frames)
    if n < 2:
        raise InputError(f"{frames.scene_dir}: SfM needs at least 2 images (got {n}); add images or give poses")
    needed = needed_registrations(options.sfm_min_registered, n)
    cameras = known_cameras(frames)
    threads = mapper_threads(options, n)

    work, image_root, names, frame_of_name, database = sfm_workspace(frames, work_dir)
    pycolmap.set_random_seed(int(options.sfm_seed))
    with _colmap_log_level(pycolmap, COLMAP_LOG_LEVEL):
        bar = tqdm(total=4, desc="sfm", unit="stage", disable=not progress, leave=False)
        bar.set_description("sfm: extracting features")
        groups = extract_features(
            database,
            image_root,
            names,
            frame_of_name,
            cameras,
            options.sfm_camera_mode,
            options.sfm_max_image_size,
        )
        bar.update(1)
        plan = matching_plan(options, frames, database, work)
        bar.set_description(f"sfm: {plan.method} matching")
        match_features(database, plan, options.sfm_seed)
        bar.update(1)
        bar.set_description("sfm: incremental mapping")
        rec = incremental_map(
            database,
            image_root,
            work,
            n,
            needed,
            options.sfm_seed,
            cameras.known,
            progress,
            focal_ratio=(options.sfm_min_focal_length_ratio, options.sfm_max_focal_length_ratio),
            threads=threads,
        )
        bar.update(1)
        bar.set_description("sfm: metric scale")
        image_to_frame = {
            iid: frame_of_name[im.name] for iid, im in rec.images.items() if im.has_pose and im.name in frame_of_name
        }
        scale = metric_scale(
            rec,
            image_to_frame,
            frames,
            options.scale,
            progress,
            assume_metric=options.assume_metric,
            camera_height_m=options.camera_height_m,
            where=str(frames.scene_dir or image_root),
        )
        rec.transform(pycolmap.Sim3d(scale.metres_per_unit, pycolmap.Rotation3d(), np.zeros(3)))
        write_model(rec, work / "sparse")
        focals = {
            f.frame_id: float(rec.cameras[rec.images[iid].camera_id].mean_focal_length())
            for iid, f in image_to_frame.items()
        }
        bar.set_description("sfm: PINHOLE intrinsics")
        intrinsics, image_paths, camera_models, undistorted = pinhole_frames(rec, image_to_frame, work, image_root)
        bar.update(1)
        bar.close()

    xyz, rgb, obs_point, obs_frame = extract_points(rec, image_to_frame)
    registered_ids = {f.frame_id for f in image_to_frame.values()}
    return SfmResult(
        poses={f.frame_id: cam_to_world(rec.images[iid]) for iid, f in image_to_frame.items()},
        intrinsics=intrinsics,
        image_paths=image_paths,
        points_xyz=xyz,
        points_rgb=rgb,
        obs_point=obs_point,
        obs_frame=obs_frame,
        scale=scale.metres_per_unit,
        scale_source=scale.source,
        n_frames=n,
        model_dir=str(work / "sparse"),
        reprojection=reprojection_stats(rec, image_to_frame),
        scale_fit=None if scale.fit is None else scale.fit.to_dict(),
        unregistered=[f.frame_id for f in frames if f.frame_id not in registered_ids],
        options={
            "matching": plan.method,
            "matching_plan": plan.to_dict(),
            "camera_mode": options.sfm_camera_mode,
            "max_image_size": options.sfm_max_image_size,
            "seed": options.sfm_seed,
            "mapper_threads": threads,
            "known_intrinsics": bool(cameras.known),
            "camera_models": sorted(camera_models),
            "n_cameras": len({rec.images[iid].camera_id for iid in image_to_frame}),
            "undistorted_dir": None if undistorted is None else str(undistorted),
        },
        metric=scale,
        focal_lengths=focals,
        camera_groups=[[frame_of_name[name].frame_id for name in g] for g in groups],
    )
