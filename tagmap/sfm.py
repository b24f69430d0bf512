"""Structure from motion with metric scale (pycolmap), for frames without given poses.

``run_sfm`` runs SIFT extraction, matching (exhaustive for small sets, sequential for ordered
sequences), incremental mapping (keeping the largest model) and, when the cameras are not pinhole,
undistortion to PINHOLE. It then puts the model in metres:

- ``depth_fit``: frames have sensor depth; the scale is the robust median of the ratios of sensor
  depth at keypoints to SfM depth of their 3D points (log-ratio outliers beyond 3 MADs rejected);
- ``given``: the caller's ``scale`` (``--scale``) multiplies SfM translations;
- ``metric_declared``: the caller says the model is already metric (``assume_metric``).

Without depth, ``scale`` or ``assume_metric`` it refuses before any work (a non-metric map would
give wrong far planes, voxel sizes and distances). An explicit ``scale`` wins over depth.

The metric model is written to ``work_dir/sparse`` (binary, COLMAP 4 files); ``SfmResult`` holds
camera-to-world poses (OpenCV axes, metres), PINHOLE intrinsics, the sparse points with the frames
observing them, and per-frame reprojection statistics. ``SfmResult.save``/``load`` persist it for
the pipeline. Also ``similarity_align`` (Umeyama) for tests and benchmarks.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
from tqdm import tqdm

from tagmap.atomic import atomic_path, write_text_atomic
from tagmap.depth import load_depth_m
from tagmap.errors import InputError, TagmapError
from tagmap.frames import DroppedFrame, Frame, FrameTable
from tagmap.readers.colmap_model import PINHOLE_MODELS, cam_to_world, pinhole_intrinsics, read_reconstruction
from tagmap.viewpoints import Intrinsics

SCALE_SOURCES = ("depth_fit", "given", "metric_declared")
EXHAUSTIVE_MAX_FRAMES = 40
RESULT_FILE = "sfm_result.json"
POINTS_FILE = "sfm_points.npz"
MIN_SCALE_SAMPLES = 20


@dataclass
class ScaleFit:
    """A robust scale estimate: metres per SfM unit, with its support."""

    scale: float
    n_samples: int
    n_inliers: int
    spread: float  # MAD of the inlier log-ratios (relative spread of the scale)

    def to_dict(self) -> dict[str, float]:
        return dict(vars(self))


@dataclass
class SfmResult:
    """What SfM produced, in metres.

    poses:        camera-to-world 4x4 per registered frame id (OpenCV axes).
    intrinsics:   PINHOLE intrinsics per registered frame id (of ``image_paths``' images).
    image_paths:  per registered frame id, the image the intrinsics belong to (the undistorted copy
                  when the camera was undistorted, else the input image).
    points_xyz:   (N, 3) float64 sparse points; ``points_rgb`` (N, 3) uint8.
    obs_point:    (M,) int index into points_xyz; ``obs_frame``: (M,) frame id of each observation.
    """

    poses: dict[str, np.ndarray]
    intrinsics: dict[str, Intrinsics]
    image_paths: dict[str, str]
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    obs_point: np.ndarray
    obs_frame: np.ndarray
    scale: float
    scale_source: str
    n_frames: int
    model_dir: str | None = None
    reprojection: dict[str, dict[str, float]] = field(default_factory=dict)
    scale_fit: dict[str, float] | None = None
    unregistered: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def n_registered(self) -> int:
        return len(self.poses)

    def points_by_frame(self) -> dict[str, np.ndarray]:
        """Per frame id, the world points it observes (for SfM-point depth statistics)."""
        order = np.argsort(self.obs_frame, kind="stable")
        frames_sorted = self.obs_frame[order]
        ids, starts = np.unique(frames_sorted, return_index=True)
        bounds = list(starts[1:]) + [len(order)]
        return {str(fid): self.points_xyz[self.obs_point[order[s:e]]] for fid, s, e in zip(ids, starts, bounds)}

    def camera_centers(self) -> dict[str, np.ndarray]:
        return {fid: T[:3, 3].copy() for fid, T in self.poses.items()}

    def summary(self) -> dict[str, Any]:
        """Numbers for the manifest and logs."""
        errs = [r["mean_error_px"] for r in self.reprojection.values() if np.isfinite(r["mean_error_px"])]
        return {
            "n_frames": self.n_frames,
            "n_registered": self.n_registered,
            "n_points3D": int(len(self.points_xyz)),
            "scale": self.scale,
            "scale_source": self.scale_source,
            "scale_fit": self.scale_fit,
            "median_reprojection_error_px": float(np.median(errs)) if errs else float("nan"),
            "unregistered": list(self.unregistered),
            "model_dir": self.model_dir,
            "options": self.options,
        }

    # --- persistence ---------------------------------------------------------------------
    def save(self, out_dir: str | os.PathLike) -> Path:
        """Write ``sfm_result.json`` and ``sfm_points.npz`` into ``out_dir`` (each atomically)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        with atomic_path(out / POINTS_FILE, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    points_xyz=self.points_xyz,
                    points_rgb=self.points_rgb,
                    obs_point=self.obs_point,
                    obs_frame=self.obs_frame.astype(str),
                )
        doc = {
            "format": "tagmap-sfm-result",
            "version": 1,
            "poses": {k: [float(v) for v in T.reshape(16)] for k, T in self.poses.items()},
            "intrinsics": {k: vars(i) for k, i in self.intrinsics.items()},
            "image_paths": self.image_paths,
            "scale": self.scale,
            "scale_source": self.scale_source,
            "n_frames": self.n_frames,
            "model_dir": self.model_dir,
            "reprojection": self.reprojection,
            "scale_fit": self.scale_fit,
            "unregistered": self.unregistered,
            "options": self.options,
        }
        write_text_atomic(out / RESULT_FILE, json.dumps(doc, indent=1, default=float))
        return out / RESULT_FILE

    @classmethod
    def load(cls, out_dir: str | os.PathLike) -> "SfmResult":
        out = Path(out_dir)
        try:
            doc = json.loads((out / RESULT_FILE).read_text())
            pts = np.load(out / POINTS_FILE, allow_pickle=False)
        except FileNotFoundError as e:
            raise InputError(f"{e.filename}: SfM result not found; re-run the poses stage") from None
        return cls(
            poses={k: np.asarray(v, dtype=np.float64).reshape(4, 4) for k, v in doc["poses"].items()},
            intrinsics={k: Intrinsics(**v) for k, v in doc["intrinsics"].items()},
            image_paths=doc["image_paths"],
            points_xyz=pts["points_xyz"],
            points_rgb=pts["points_rgb"],
            obs_point=pts["obs_point"],
            obs_frame=pts["obs_frame"].astype(object),
            scale=float(doc["scale"]),
            scale_source=doc["scale_source"],
            n_frames=int(doc["n_frames"]),
            model_dir=doc.get("model_dir"),
            reprojection=doc.get("reprojection", {}),
            scale_fit=doc.get("scale_fit"),
            unregistered=doc.get("unregistered", []),
            options=doc.get("options", {}),
        )


# --- geometry helpers -----------------------------------------------------------------------


def similarity_align(src_points: np.ndarray, dst_points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama 1991): ``dst ~= s * R @ src + t``; returns (s, R, t)."""
    src = np.asarray(src_points, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst_points, dtype=np.float64).reshape(-1, 3)
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"similarity_align needs >= 3 corresponding points (got {len(src)} and {len(dst)})")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def robust_scale(sensor_depth: np.ndarray, sfm_depth: np.ndarray, n_mad: float = 3.0) -> ScaleFit:
    """Metres per SfM unit from paired depths: median of the ratios after log-MAD outlier rejection.

    Pairs with a non-positive or non-finite depth are ignored. Rejecting outliers in log space
    treats a factor-2 error the same in both directions (depth edges, mismatched keypoints).
    """
    d = np.asarray(sensor_depth, dtype=np.float64).reshape(-1)
    z = np.asarray(sfm_depth, dtype=np.float64).reshape(-1)
    ok = np.isfinite(d) & np.isfinite(z) & (d > 0) & (z > 0)
    logr = np.log(d[ok] / z[ok])
    if logr.size < MIN_SCALE_SAMPLES:
        raise TagmapError(
            f"only {logr.size} keypoints have both sensor depth and an SfM point; cannot fit a metric scale "
            "(pass --scale or check the depth images)"
        )
    med = np.median(logr)
    mad = 1.4826 * np.median(np.abs(logr - med))
    keep = np.abs(logr - med) <= max(n_mad * mad, 1e-6)
    med = float(np.median(logr[keep]))
    spread = float(1.4826 * np.median(np.abs(logr[keep] - med)))
    return ScaleFit(scale=float(math.exp(med)), n_samples=int(logr.size), n_inliers=int(keep.sum()), spread=spread)


def sample_depth_at(depth: np.ndarray, xy: np.ndarray, radius: int = 2, max_relative_range: float = 0.03) -> np.ndarray:
    """Sensor depth at sub-pixel positions ``xy`` (depth-image pixels, COLMAP convention), robustly.

    The value is the median of the (2r+1)^2 window around the pixel; a window with an invalid
    pixel or a depth range above ``max_relative_range`` of its median (a depth edge, where RGB /
    depth misregistration or a keypoint on a silhouette picks the wrong surface) gives 0 (invalid).
    """
    h, w = depth.shape
    # Pixel (u, v) covers [u, u+1) x [v, v+1) in COLMAP's convention, so floor gives the index.
    u = np.floor(xy[:, 0]).astype(np.int64)
    v = np.floor(xy[:, 1]).astype(np.int64)
    inside = (u >= radius) & (u < w - radius) & (v >= radius) & (v < h - radius)
    out = np.zeros(len(xy), dtype=np.float64)
    if not inside.any():
        return out
    off = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(off, off)
    patches = depth[v[inside, None] + dv.reshape(1, -1), u[inside, None] + du.reshape(1, -1)].astype(np.float64)
    med = np.median(patches, axis=1)
    ok = (patches.min(axis=1) > 0) & ((patches.max(axis=1) - patches.min(axis=1)) <= max_relative_range * med)
    out[np.flatnonzero(inside)[ok]] = med[ok]
    return out


def _keypoint_depth_pairs(
    rec, image_to_frame: Mapping[int, Frame], depth_scale: float | None, depth_max_m: float | None, progress: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(sensor depth, SfM depth) at every triangulated keypoint of every registered frame with depth."""
    sensor_all, sfm_all = [], []
    items = [(iid, f) for iid, f in image_to_frame.items() if f.depth_path is not None]
    for iid, frame in tqdm(items, desc="sfm: fitting metric scale", unit="frame", disable=not progress, leave=False):
        image = rec.images[iid]
        pts2d = image.points2D
        pid = np.fromiter((p.point3D_id for p in pts2d), dtype=np.uint64, count=len(pts2d))
        valid = pid != np.uint64(2**64 - 1)
        if not valid.any():
            continue
        xy = np.array([pts2d[i].xy for i in np.flatnonzero(valid)], dtype=np.float64)
        xyz = np.array([rec.points3D[int(p)].xyz for p in pid[valid]], dtype=np.float64)
        cfw = image.cam_from_world().matrix()
        z = xyz @ cfw[2, :3] + cfw[2, 3]
        depth = load_depth_m(frame.depth_path, depth_scale, depth_max_m)
        cam = rec.cameras[image.camera_id]
        sx, sy = depth.shape[1] / cam.width, depth.shape[0] / cam.height
        sensor_all.append(sample_depth_at(depth, xy * np.array([sx, sy])))
        sfm_all.append(z)
    if not sensor_all:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(sensor_all), np.concatenate(sfm_all)


def _extract_points(rec, image_to_frame: Mapping[int, Frame]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ids = sorted(rec.points3D.keys())
    index_of = {pid: i for i, pid in enumerate(ids)}
    xyz = np.array([rec.points3D[p].xyz for p in ids], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[p].color for p in ids], dtype=np.uint8).reshape(-1, 3)
    obs_point, obs_frame = [], []
    for p in ids:
        for el in rec.points3D[p].track.elements:
            frame = image_to_frame.get(el.image_id)
            if frame is not None:
                obs_point.append(index_of[p])
                obs_frame.append(frame.frame_id)
    return xyz, rgb, np.asarray(obs_point, dtype=np.int64), np.asarray(obs_frame, dtype=object)


def _reprojection_stats(rec, image_to_frame: Mapping[int, Frame]) -> dict[str, dict[str, float]]:
    out = {}
    for iid, frame in image_to_frame.items():
        image = rec.images[iid]
        pts2d = [p for p in image.points2D if p.has_point3D()]
        if not pts2d:
            out[frame.frame_id] = {"n_points": 0, "mean_error_px": float("nan"), "median_error_px": float("nan")}
            continue
        xy = np.array([p.xy for p in pts2d])
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in pts2d])
        cfw = image.cam_from_world().matrix()
        cam_pts = xyz @ cfw[:, :3].T + cfw[:, 3]
        proj = np.asarray(rec.cameras[image.camera_id].img_from_cam(cam_pts), dtype=np.float64)
        err = np.linalg.norm(proj - xy, axis=1)
        out[frame.frame_id] = {
            "n_points": int(len(pts2d)),
            "mean_error_px": float(err.mean()),
            "median_error_px": float(np.median(err)),
        }
    return out


# --- the run ----------------------------------------------------------------------------------


def _needed(min_registered: float, n: int) -> int:
    if isinstance(min_registered, float) and min_registered <= 1.0:
        return max(2, int(math.ceil(min_registered * n))) if n >= 2 else n
    return int(min_registered)


def _write_model(rec, target: Path) -> None:
    """Write a reconstruction to ``target`` atomically (a temporary folder renamed into place)."""
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    old = target.with_name(f".{target.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if target.exists():
        target.rename(old)
    tmp.rename(target)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def _colmap_log_level(pycolmap, level: int) -> Iterator[None]:
    """COLMAP's glog threshold set to ``level`` for the duration of a run, then restored."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def run_sfm(
    frames: FrameTable,
    work_dir: str | os.PathLike,
    matching: str = "auto",
    camera_mode: str = "auto",
    max_image_size: int = 1024,
    min_registered: float = 0.5,
    seed: int = 0,
    scale: float | None = None,
    assume_metric: bool = False,
    progress: bool = True,
    *,
    use_known_intrinsics: bool = True,
    num_threads: int = -1,
    sequential_overlap: int = 10,
    max_num_features: int = 8192,
    refine_focal_length: bool | None = None,
    colmap_log_level: int = 1,
) -> SfmResult:
    """Estimate camera poses (and intrinsics) of ``frames`` with pycolmap, in metres.

    matching:       "auto" (exhaustive up to 40 frames, else sequential), "exhaustive", "sequential".
    camera_mode:    "auto" (one camera when the known intrinsics agree, else pycolmap's AUTO by
                    image size / EXIF), "single", "per_image".
    max_image_size: longest image side for feature extraction (keypoints are in full-size pixels).
    min_registered: a fraction (<= 1.0, float) or a count of frames that must register.
    seed:           pycolmap's random seed (mapping is then repeatable on one machine).
    scale / assume_metric: see the module docstring.
    use_known_intrinsics: when every frame has intrinsics, fix the camera model to PINHOLE with them.
    refine_focal_length: refine focal lengths in bundle adjustment (default: only when the
                    intrinsics are not known).
    colmap_log_level: COLMAP's glog threshold while running (0 info, 1 warnings, 2 errors); the
                    tqdm bars show progress, so the per-image INFO chatter is off by default.
    """
    import pycolmap

    n = len(frames)
    if n < 2:
        raise InputError(f"{frames.scene_dir}: SfM needs at least 2 images (got {n}); add images or give poses")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise InputError(f"--scale must be a positive number (got {scale})")
    any_depth = any(f.depth_path is not None for f in frames)
    if scale is None and not any_depth and not assume_metric:
        raise TagmapError(
            f"{frames.scene_dir}: SfM without depth has no metric scale; pass --scale (metres per SfM unit), "
            "add depth/ images, or declare the model metric (--assume-metric)"
        )
    if matching == "auto":
        matching = "exhaustive" if n <= EXHAUSTIVE_MAX_FRAMES else "sequential"
    if matching not in ("exhaustive", "sequential"):
        raise InputError(f"matching {matching!r} is unknown; use auto, exhaustive or sequential")
    if camera_mode not in ("auto", "single", "per_image"):
        raise InputError(f"camera mode {camera_mode!r} is unknown; use auto, single or per_image")
    needed = _needed(min_registered, n)

    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    image_root = Path(os.path.commonpath([str(Path(f.image_path).parent) for f in frames]))
    names = [Path(f.image_path).relative_to(image_root).as_posix() for f in frames]
    frame_of_name = dict(zip(names, frames))
    database = work / "database.db"
    for stale in (database, work / "database.db-wal", work / "database.db-shm"):
        stale.unlink(missing_ok=True)
    pycolmap.set_random_seed(int(seed))
    with _colmap_log_level(pycolmap, colmap_log_level):
        bar = tqdm(total=4, desc="sfm", unit="stage", disable=not progress, leave=False)
        # 1. Features. Known, shared intrinsics become a fixed-model PINHOLE prior.
        reader = pycolmap.ImageReaderOptions()
        intr = [f.intrinsics for f in frames]
        known = use_known_intrinsics and all(k is not None for k in intr)
        shared = known and len({(k.fx, k.fy, k.cx, k.cy, k.width, k.height) for k in intr}) == 1
        if known:
            reader.camera_model = "PINHOLE"
            if shared:
                k = intr[0]
                reader.camera_params = f"{k.fx},{k.fy},{k.cx},{k.cy}"
        mode = {
            "single": pycolmap.CameraMode.SINGLE,
            "per_image": pycolmap.CameraMode.PER_IMAGE,
            "auto": pycolmap.CameraMode.SINGLE
            if shared
            else (pycolmap.CameraMode.PER_IMAGE if known else pycolmap.CameraMode.AUTO),
        }[camera_mode]
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = int(max_image_size)
        extraction.num_threads = int(num_threads)
        extraction.sift.max_num_features = int(max_num_features)
        bar.set_description("sfm: extracting features")
        pycolmap.extract_features(
            str(database),
            str(image_root),
            image_names=names,
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        if known and not shared:
            _set_database_cameras(database, frame_of_name)
        bar.update(1)

        # 2. Matching.
        bar.set_description(f"sfm: {matching} matching")
        match_opts = pycolmap.FeatureMatchingOptions()
        match_opts.num_threads = int(num_threads)
        if matching == "exhaustive":
            pycolmap.match_exhaustive(str(database), matching_options=match_opts, device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(sequential_overlap)
            pycolmap.match_sequential(
                str(database), matching_options=match_opts, pairing_options=pairing, device=pycolmap.Device.cpu
            )
        bar.update(1)

        # 3. Incremental mapping; keep the model with the most registered images.
        bar.set_description("sfm: incremental mapping")
        opts = pycolmap.IncrementalPipelineOptions()
        opts.random_seed = int(seed)
        opts.mapper.random_seed = int(seed)
        opts.triangulation.random_seed = int(seed)
        opts.num_threads = int(num_threads)
        opts.min_model_size = int(min(opts.min_model_size, max(2, needed)))
        if refine_focal_length is None:
            # Given intrinsics are trusted as calibrated. Refining them lets bundle adjustment trade
            # focal length against depth: on 7-Scenes it moved f from 585 to 538 and biased the
            # depth-fitted scale by 3 % (fixed: 0.8 %).
            refine_focal_length = not known
        opts.ba_refine_focal_length = bool(refine_focal_length)
        opts.mapper.abs_pose_refine_focal_length = bool(refine_focal_length)
        if known:
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
        models_dir = work / "models"
        shutil.rmtree(models_dir, ignore_errors=True)
        models_dir.mkdir()
        reg_bar = tqdm(total=n, desc="sfm: registered images", unit="img", disable=not progress, leave=False)
        models = pycolmap.incremental_mapping(
            str(database), str(image_root), str(models_dir), options=opts, next_image_callback=lambda: reg_bar.update(1)
        )
        reg_bar.close()
        bar.update(1)
        if not models:
            raise InputError(
                f"{image_root}: SfM built no model from {n} images (too few matches); "
                "use overlapping, textured images or give poses"
            )
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        n_reg = rec.num_reg_images()
        if n_reg < needed:
            sizes = sorted((r.num_reg_images() for r in models.values()), reverse=True)
            raise InputError(
                f"{image_root}: SfM registered only {n_reg} of {n} images (at least {needed} required; "
                f"model sizes {sizes}); add overlapping images or lower --min-registered"
            )

        # 4. Metric scale.
        bar.set_description("sfm: metric scale")
        image_to_frame = {
            iid: frame_of_name[im.name] for iid, im in rec.images.items() if im.has_pose and im.name in frame_of_name
        }
        fit = None
        if scale is not None:
            metres_per_unit, source = float(scale), "given"
        elif any(f.depth_path is not None for f in frames):  # frames without depth just add no samples
            sensor, sfm_z = _keypoint_depth_pairs(rec, image_to_frame, frames.depth_scale, frames.depth_max_m, progress)
            fit = robust_scale(sensor, sfm_z)
            metres_per_unit, source = fit.scale, "depth_fit"
        else:
            metres_per_unit, source = 1.0, "metric_declared"
        rec.transform(pycolmap.Sim3d(metres_per_unit, pycolmap.Rotation3d(), np.zeros(3)))
        _write_model(rec, work / "sparse")
        shutil.rmtree(models_dir, ignore_errors=True)

        # 5. PINHOLE intrinsics: undistort when the estimated camera has distortion.
        image_paths = {f.frame_id: f.image_path for f in image_to_frame.values()}
        camera_models = {rec.cameras[rec.images[iid].camera_id].model_name for iid in image_to_frame}
        intrinsics_rec = rec
        undistorted = None
        if camera_models - set(PINHOLE_MODELS):
            bar.set_description("sfm: undistorting to PINHOLE")
            undistorted = work / "undistorted"
            shutil.rmtree(undistorted, ignore_errors=True)
            pycolmap.undistort_images(str(undistorted), str(work / "sparse"), str(image_root), output_type="COLMAP")
            intrinsics_rec = read_reconstruction(undistorted / "sparse")
            image_paths = {
                f.frame_id: str(undistorted / "images" / Path(f.image_path).relative_to(image_root))
                for f in image_to_frame.values()
            }
        intrinsics = {}
        by_name = {im.name: im for im in intrinsics_rec.images.values()}
        for iid, frame in image_to_frame.items():
            cam = intrinsics_rec.cameras[by_name[rec.images[iid].name].camera_id]
            intrinsics[frame.frame_id] = pinhole_intrinsics(cam)
        bar.update(1)
        bar.close()

        xyz, rgb, obs_point, obs_frame = _extract_points(rec, image_to_frame)
        registered_ids = {f.frame_id for f in image_to_frame.values()}
        return SfmResult(
            poses={f.frame_id: cam_to_world(rec.images[iid]) for iid, f in image_to_frame.items()},
            intrinsics=intrinsics,
            image_paths=image_paths,
            points_xyz=xyz,
            points_rgb=rgb,
            obs_point=obs_point,
            obs_frame=obs_frame,
            scale=metres_per_unit,
            scale_source=source,
            n_frames=n,
            model_dir=str(work / "sparse"),
            reprojection=_reprojection_stats(rec, image_to_frame),
            scale_fit=None if fit is None else fit.to_dict(),
            unregistered=[f.frame_id for f in frames if f.frame_id not in registered_ids],
            options={
                "matching": matching,
                "camera_mode": camera_mode,
                "max_image_size": max_image_size,
                "seed": seed,
                "known_intrinsics": bool(known),
                "camera_models": sorted(camera_models),
                "undistorted_dir": None if undistorted is None else str(undistorted),
            },
        )


def _set_database_cameras(database: Path, frame_of_name: Mapping[str, Frame]) -> None:
    """Give each image's camera in the database its frame's known PINHOLE intrinsics."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        for image in db.read_all_images():
            k = frame_of_name[image.name].intrinsics
            cam = db.read_camera(image.camera_id)
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.width, cam.height = k.width, k.height
            cam.params = [k.fx, k.fy, k.cx, k.cy]
            cam.has_prior_focal_length = True
            db.update_camera(cam)
    finally:
        db.close()


def sfm_result_from_model(
    model_dir: str | os.PathLike, frames: FrameTable, scale: float = 1.0, scale_source: str = "metric_declared"
) -> SfmResult:
    """An ``SfmResult`` from an existing COLMAP model (given-poses input), for Poisson meshing and
    SfM-point depth statistics. Images are matched to frames by file stem."""
    rec = read_reconstruction(Path(model_dir))
    if scale != 1.0:
        import pycolmap

        rec.transform(pycolmap.Sim3d(float(scale), pycolmap.Rotation3d(), np.zeros(3)))
    by_stem = {f.frame_id: f for f in frames}
    image_to_frame = {
        iid: by_stem[im.name.rsplit(".", 1)[0]]
        for iid, im in rec.images.items()
        if im.has_pose and im.name.rsplit(".", 1)[0] in by_stem
    }
    xyz, rgb, obs_point, obs_frame = _extract_points(rec, image_to_frame)
    return SfmResult(
        poses={f.frame_id: cam_to_world(rec.images[iid]) for iid, f in image_to_frame.items()},
        intrinsics={f.frame_id: f.intrinsics for f in image_to_frame.values() if f.intrinsics is not None},
        image_paths={f.frame_id: f.image_path for f in image_to_frame.values()},
        points_xyz=xyz,
        points_rgb=rgb,
        obs_point=obs_point,
        obs_frame=obs_frame,
        scale=float(scale),
        scale_source=scale_source,
        n_frames=len(frames),
        model_dir=str(model_dir),
        reprojection=_reprojection_stats(rec, image_to_frame),
    )


def apply_sfm(frames: FrameTable, result: SfmResult) -> FrameTable:
    """The frame table with SfM poses, PINHOLE intrinsics and (undistorted) image paths.

    Frames SfM did not register are dropped, with the reason recorded.
    """
    kept, dropped = [], list(frames.dropped)
    for f in frames:
        if f.frame_id in result.poses:
            kept.append(
                Frame(
                    f.frame_id,
                    result.image_paths.get(f.frame_id, f.image_path),
                    f.depth_path,
                    f.labels_path,
                    result.poses[f.frame_id],
                    result.intrinsics[f.frame_id],
                )
            )
        else:
            dropped.append(DroppedFrame(f.frame_id, f.image_path, "not registered by SfM"))
    extra = dict(frames.extra)
    extra["sfm"] = {"scale": result.scale, "scale_source": result.scale_source, "model_dir": result.model_dir}
    return frames.with_frames(kept, dropped=dropped, extra=extra, world_up=None)  # the SfM frame has no known up
