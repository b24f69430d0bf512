"""Structure from motion with metric scale (pycolmap), for frames without given poses.

``run_sfm(frames, work_dir, options: PosesOptions)`` runs the steps of this package over one
``PosesOptions`` (``options``: the pipeline's poses stage options):

1. ``extract``: SIFT features; known, shared intrinsics become a fixed PINHOLE prior, unknown ones
   one camera per folder, image size and EXIF camera;
2. ``match``: exhaustive for small sets, sequential for ordered sequences;
3. ``mapping``: incremental mapping, keeping the model with most registered images;
4. ``scale``: the model put in metres: ``depth_fit`` (frames have sensor depth; the robust
   median of sensor depth at keypoints over SfM depth of their 3D points, log-ratio outliers
   beyond 3 MADs rejected), ``given`` (the caller's ``scale``, ``--scale``), ``metric_declared``
   (``assume_metric``) or, with none of these, ``prior``: estimated from the model's geometry
   (``cues``, ``gravity``: camera height above the fitted floor, floor-to-ceiling), refused in one
   line when no cue fits (a non-metric map would give wrong far planes, voxel sizes and
   distances). An explicit scale wins over depth. ``sanity`` then checks the geometry;
5. ``undistort``: when the cameras are not pinhole, undistortion to PINHOLE.

The metric model is written to ``work_dir/sparse`` (binary, COLMAP 4 files); ``SfmResult``
(``result``) holds camera-to-world poses (OpenCV axes, metres), PINHOLE intrinsics, the sparse
points with the frames observing them, and per-frame reprojection statistics. Also
``similarity_align`` (Umeyama) for the aligned pose mode, tests and benchmarks.

The names below are imported lazily, so ``tagmap.sfm.options`` stays free of numpy (the CLI
builds its flags from it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tagmap.lazy import lazy_attribute

if TYPE_CHECKING:  # the names as mypy sees them; at run time they load on first use
    from tagmap.sfm.options import PosesOptions, SfmOptions
    from tagmap.sfm.result import SCALE_SOURCES, ScaleFit, SfmResult, sfm_result_from_model
    from tagmap.sfm.run import run_sfm
    from tagmap.sfm.scale import robust_scale, sample_depth_at, similarity_align

_EXPORTS = {  # submodule -> the names it exports
    "tagmap.sfm.options": "PosesOptions SfmOptions",
    "tagmap.sfm.result": "SCALE_SOURCES ScaleFit SfmResult sfm_result_from_model",
    "tagmap.sfm.run": "run_sfm",
    "tagmap.sfm.scale": "robust_scale sample_depth_at similarity_align",
}

__all__ = [
    "SCALE_SOURCES",
    "ScaleFit",
    "PosesOptions",
    "SfmOptions",
    "SfmResult",
    "robust_scale",
    "run_sfm",
    "sample_depth_at",
    "sfm_result_from_model",
    "similarity_align",
]


def __getattr__(name: str) -> Any:
    return lazy_attribute(__name__, _EXPORTS, name)
