"""What SfM produced, in metres (``SfmResult``), and the same from an existing COLMAP model."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.frames import Frame, FrameTable
from tagmap.readers.colmap_model import cam_to_world, read_reconstruction
from tagmap.viewpoints import Intrinsics

SCALE_SOURCES = ("depth_fit", "given", "metric_declared", "prior")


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
    metric: Any = None  # tagmap.sfm.scale.MetricScale (run_sfm)
    focal_lengths: dict[str, float] = field(default_factory=dict)  # per frame id, pixels
    camera_groups: list[list[str]] = field(default_factory=list)  # frame ids of one physical camera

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


def extract_points(rec, image_to_frame: Mapping[int, Frame]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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


def reprojection_stats(rec, image_to_frame: Mapping[int, Frame]) -> dict[str, dict[str, float]]:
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
    xyz, rgb, obs_point, obs_frame = extract_points(rec, image_to_frame)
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
        reprojection=reprojection_stats(rec, image_to_frame),
    )
