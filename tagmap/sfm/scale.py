"""The metric scale of an SfM model, and similarity alignment (Umeyama).

``depth_fit``: frames have sensor depth; the scale is the robust median of the ratios of sensor
depth at keypoints to SfM depth of their 3D points (log-ratio outliers beyond 3 MADs rejected).
``prior``: no depth, no ``--scale``: estimated from the model's geometry (``tagmap.sfm.cues``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from tagmap.depth import load_depth_m
from tagmap.errors import TagmapError
from tagmap.frames import Frame, FrameTable
from tagmap.sfm.result import ScaleFit

if TYPE_CHECKING:
    from tagmap.sfm.cues import PriorScale

MIN_SCALE_SAMPLES = 20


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


# scale_source (manifest ``scale.scale_source``) -> ``metric_scale.source``
METRIC_SOURCES = {"depth_fit": "depth", "given": "given", "prior": "prior", "metric_declared": "assumed"}


@dataclass(frozen=True)
class MetricScale:
    """Metres per model unit, where it came from, the depth fit or scale cues behind it (if any)
    and its relative uncertainty (1 sigma; None when given or assumed)."""

    metres_per_unit: float
    source: str  # scale_source: depth_fit | given | prior | metric_declared
    fit: ScaleFit | None = None
    prior: PriorScale | None = None
    uncertainty: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The manifest's ``metric_scale``: ``{value, source, cues, uncertainty}`` (and details)."""
        out: dict[str, Any] = {
            "value": float(self.metres_per_unit),
            "source": METRIC_SOURCES[self.source],
            "cues": [c.to_dict() for c in self.prior.cues] if self.prior is not None else [],
            "uncertainty": None if self.uncertainty is None else round(float(self.uncertainty), 4),
        }
        if self.source == "depth_fit":
            out["cues"] = [{"cue": "sensor_depth", **(self.fit.to_dict() if self.fit else {})}]
        if self.prior is not None:
            out["estimate"] = self.prior.to_dict()
        return out

    def describe(self) -> str:
        """The build log's line: ``scale 0.27 +/- 12 % from camera height; override with --scale``."""
        if self.source == "prior" and self.prior is not None:
            return f"scale {self.prior.describe()}; override with --scale"
        if self.source == "depth_fit":
            pm = "" if self.uncertainty is None else f" +/- {100 * self.uncertainty:.1f} %"
            return f"scale {self.metres_per_unit:.4g}{pm} from sensor depth; override with --scale"
        if self.source == "given":
            return f"scale {self.metres_per_unit:.4g} given (--scale)"
        return f"scale {self.metres_per_unit:.4g} assumed: the model is taken as metric (--assume-metric)"


def depth_uncertainty(fit: ScaleFit) -> float:
    """Standard error of a median of log ratios (1.2533 sigma / sqrt(n)), at least 0.5 %: the
    depth sensor's own calibration."""
    return max(1.2533 * fit.spread / math.sqrt(max(fit.n_inliers, 1)), 0.005)


def metric_scale(
    rec,
    image_to_frame: Mapping[int, Frame],
    frames: FrameTable,
    scale: float | None,
    progress: bool,
    *,
    assume_metric: bool = False,
    camera_height_m: float | None = None,
    where: str = "SfM",
) -> MetricScale:
    """The scale of ``rec``: given (``--scale``), else fitted to sensor depth, else declared metric
    (``--assume-metric``), else estimated from the model's geometry (``tagmap.sfm.cues``; raises
    ``ScaleRefusal`` when no cue fits)."""
    if scale is not None:
        return MetricScale(float(scale), "given")
    if any(f.depth_path is not None for f in frames):  # frames without depth just add no samples
        sensor, sfm_z = _keypoint_depth_pairs(rec, image_to_frame, frames.depth_scale, frames.depth_max_m, progress)
        fit = robust_scale(sensor, sfm_z)
        return MetricScale(fit.scale, "depth_fit", fit, uncertainty=depth_uncertainty(fit))
    if assume_metric:
        return MetricScale(1.0, "metric_declared")
    from tagmap.readers.colmap_model import cam_to_world
    from tagmap.sfm.cues import estimate_scale

    poses = np.stack([cam_to_world(rec.images[iid]) for iid in image_to_frame])
    points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    prior = estimate_scale(poses, points, where, camera_height_m)
    return MetricScale(prior.scale, "prior", prior=prior, uncertainty=prior.uncertainty)
