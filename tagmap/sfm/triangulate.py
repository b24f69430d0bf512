"""Points for inputs that come with poses but without depth (ScanNet's mmdet3d posed images,
nerfstudio without depth): SIFT, matching, then pycolmap's ``triangulate_points`` with the
given poses and intrinsics held fixed (no bundle adjustment moves them), in the poses' metres.

The points feed what SfM points feed otherwise: the Poisson mesh and per-frame depth statistics
(far planes). Frames that see too few points keep no SfM depth; the depth stage then gives them
the default far plane (``DepthOptions.default_far_m``) and records it. Features and matching are
the SfM steps' own (``tagmap.sfm.extract``, ``tagmap.sfm.match``).
"""

from __future__ import annotations

import os

import numpy as np

from tagmap.frames import FrameTable
from tagmap.sfm.extract import extract_features, known_cameras
from tagmap.sfm.match import match_features, matching_method
from tagmap.sfm.result import SfmResult, extract_points, reprojection_stats

MIN_POINTS_PER_FRAME = 20  # fewer triangulated points than this: the frame's depth is unknown


def triangulate_known_poses(
    frames: FrameTable, work_dir: str | os.PathLike, max_image_size: int = 1024, seed: int = 0
) -> SfmResult:
    """Triangulate points seen by ``frames`` (every frame posed, with intrinsics) with the poses fixed.

    Returns an ``SfmResult`` whose poses are the given ones (scale 1, ``scale_source``
    ``"given poses"``); it may hold no points (nothing matched), which callers handle."""
    import pycolmap

    from tagmap.sfm.run import COLMAP_LOG_LEVEL, _colmap_log_level, sfm_workspace

    work, image_root, names, frame_of_name, database = sfm_workspace(frames, work_dir)
    pycolmap.set_random_seed(int(seed))
    with _colmap_log_level(pycolmap, COLMAP_LOG_LEVEL):
        cameras = known_cameras(frames)
        extract_features(database, image_root, names, frame_of_name, cameras, "auto", max_image_size)
        match_features(database, matching_method("auto", len(frames)))
        rec = pycolmap.Reconstruction()
        db = pycolmap.Database.open(str(database))
        try:
            for camera in db.read_all_cameras():
                rec.add_camera_with_trivial_rig(camera)
            for image in db.read_all_images():
                f = frame_of_name[image.name]
                assert f.T_world_cam is not None  # callers pass posed frames
                T = np.linalg.inv(f.T_world_cam)
                posed = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id)
                rec.add_image_with_trivial_frame(posed, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
        finally:
            db.close()
        out = work / "triangulated"
        out.mkdir(exist_ok=True)
        rec = pycolmap.triangulate_points(rec, str(database), str(image_root), str(out), refine_intrinsics=False)
    image_to_frame = {iid: frame_of_name[im.name] for iid, im in rec.images.items() if im.name in frame_of_name}
    xyz, rgb, obs_point, obs_frame = extract_points(rec, image_to_frame)
    return SfmResult(
        poses={f.frame_id: np.asarray(f.T_world_cam) for f in frames},
        intrinsics={f.frame_id: f.intrinsics for f in frames if f.intrinsics is not None},
        image_paths={f.frame_id: f.image_path for f in frames},
        points_xyz=xyz,
        points_rgb=rgb,
        obs_point=obs_point,
        obs_frame=obs_frame,
        scale=1.0,
        scale_source="given poses",
        n_frames=len(frames),
        model_dir=str(out),
        reprojection=reprojection_stats(rec, image_to_frame),
    )
