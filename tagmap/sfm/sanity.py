"""The geometry sanity report of a posed model: what it is, what is implausible, what is borderline.

``geometry_report`` measures, in metres: the registered fraction, the median reprojection error,
the focal lengths of each physical camera (images of one folder, size and EXIF camera: SfM may
still have given them several cameras) and their spread, the scene's extent (2-98 % box of
points and cameras) and the cameras' distance to the floor. It returns the figures with two lists:

- ``errors`` (the build fails with the first, one line naming the cause and the fix): focal
  lengths of one camera spread over ``MAX_FOCAL_SPREAD`` (2x), a scene wider than
  ``max_scene_extent_m`` (an indoor scene is not 100 m across), cameras under the floor;
- ``warnings`` (kept in the manifest, shown by ``tagmap info`` and ``tagmap verify``, which still
  exits 0): fewer than ``WARN_REGISTERED`` of the frames registered, a median reprojection error
  over ``WARN_REPROJECTION_PX``, a focal spread over ``WARN_FOCAL_SPREAD``, a scene over half the
  limit, a camera height outside ``WARN_CAMERA_HEIGHT_M``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

MAX_FOCAL_SPREAD = 2.0
WARN_FOCAL_SPREAD = 1.3
WARN_REGISTERED = 0.8
WARN_REPROJECTION_PX = 2.0
WARN_CAMERA_HEIGHT_M = (0.3, 2.5)
MAX_SHARE_UNDER_FLOOR = 0.2
UPSIDE_DOWN_DEG = 120.0


def _r(x: float | None, digits: int = 4) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), digits)


def focal_spread(focals: Mapping[str, float], groups: Sequence[Sequence[str]]) -> tuple[float, float, float]:
    """(spread, min, max) of the focal lengths within the worst group of frames of one camera."""
    worst = (1.0, float("nan"), float("nan"))
    for group in groups:
        f = np.array([focals[i] for i in group if i in focals], dtype=np.float64)
        f = f[np.isfinite(f) & (f > 0)]
        if len(f) == 0:
            continue
        spread = float(f.max() / f.min())
        if np.isnan(worst[1]) or spread > worst[0]:
            worst = (spread, float(f.min()), float(f.max()))
    return worst


def geometry_report(
    where: str,
    *,
    n_frames: int,
    centres: np.ndarray,
    points: np.ndarray | None = None,
    reprojection: Mapping[str, Mapping[str, float]] | None = None,
    focals: Mapping[str, float] | None = None,
    camera_groups: Sequence[Sequence[str]] = (),
    camera_to_floor_m: np.ndarray | None = None,
    floor_known_up: bool = False,
    cameras_up_deg: float | None = None,
    max_scene_extent_m: float = 100.0,
    metric: bool = True,
) -> dict[str, Any]:
    """The report (module docstring). ``centres`` (metres) of the registered cameras;
    ``camera_to_floor_m``: each camera's height above the fitted floor (negative: under it);
    ``floor_known_up``: the floor was fitted along an up the input gives, so cameras may be under
    it; ``cameras_up_deg``: the angle between that up and the cameras' own (upright cameras: over
    UPSIDE_DOWN_DEG means they hang under the floor, upside down); ``metric``: the scale is real
    (not ``--assume-metric``), so sizes can be judged."""
    from tagmap.sfm.cues import robust_extent

    C = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    P = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    errors: list[str] = []
    warnings: list[str] = []
    registered = len(C) / max(n_frames, 1)
    if registered < WARN_REGISTERED:
        warnings.append(f"only {len(C)} of {n_frames} frames ({100 * registered:.0f} %) have poses")
    errs = [r.get("median_error_px", np.nan) for r in (reprojection or {}).values()]
    errs = [e for e in errs if np.isfinite(e)]
    reproj = float(np.median(errs)) if errs else None
    if reproj is not None and reproj > WARN_REPROJECTION_PX:
        warnings.append(f"median reprojection error {reproj:.2f} px (over {WARN_REPROJECTION_PX:g} px)")
    spread, f_lo, f_hi = focal_spread(focals or {}, camera_groups) if focals else (None, None, None)
    if spread is not None and spread > MAX_FOCAL_SPREAD:
        errors.append(
            f"{where}: SfM gave one camera focal lengths of {f_lo:.0f}-{f_hi:.0f} px ({spread:.1f}x, over "
            f"{MAX_FOCAL_SPREAD:g}x): its calibration failed; give the intrinsics (--intrinsics-file) or share one "
            "camera (--sfm-camera-mode single)"
        )
    elif spread is not None and spread > WARN_FOCAL_SPREAD:
        warnings.append(f"focal lengths of one camera spread {f_lo:.0f}-{f_hi:.0f} px ({spread:.2f}x)")
    extent = robust_extent(P, C) if len(C) else 0.0
    if metric and extent > max_scene_extent_m:
        errors.append(
            f"{where}: the posed scene is {extent:.0f} m across (over --max-scene-extent-m {max_scene_extent_m:g}): "
            "its metric scale is wrong (pass --scale) or it is no indoor scene (raise --max-scene-extent-m)"
        )
    elif metric and extent > max_scene_extent_m / 2:
        warnings.append(f"the scene is {extent:.0f} m across, large for an indoor scene")
    height = None
    if camera_to_floor_m is not None and len(camera_to_floor_m):
        h = np.asarray(camera_to_floor_m, dtype=np.float64)
        height = float(np.median(h))
        under = int((h < 0).sum())
        if floor_known_up and under > MAX_SHARE_UNDER_FLOOR * len(h):
            errors.append(
                f"{where}: {under} of {len(h)} cameras are under the floor: the up direction is wrong (check --up) "
                "or the poses are mirrored"
            )
        elif metric and not WARN_CAMERA_HEIGHT_M[0] <= height <= WARN_CAMERA_HEIGHT_M[1]:
            warnings.append(f"the cameras are {height:.2f} m above the floor, unusual for a person or robot")
    if cameras_up_deg is not None and cameras_up_deg > UPSIDE_DOWN_DEG:
        errors.append(
            f"{where}: the cameras are upside down under the world's up ({cameras_up_deg:.0f} degrees from their own "
            "up): the up direction is wrong (check --up) or the poses are mirrored"
        )
    return {
        "registered_fraction": _r(registered),
        "n_registered": len(C),
        "n_frames": int(n_frames),
        "median_reprojection_error_px": _r(reproj, 3),
        "focal_spread": _r(spread),
        "focal_length_px": None if f_lo is None else {"min": _r(f_lo, 2), "max": _r(f_hi, 2)},
        "scene_extent_m": _r(extent, 3),
        "camera_to_floor_m": _r(height, 3),
        "errors": errors,
        "warnings": warnings,
    }
