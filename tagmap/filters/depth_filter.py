"""The depth filter (paper, appendix): drop frames whose mean or median valid depth is under 0.6 m.

Views of a wall or a cupboard door from close up would smear every tag across the room. Depth
statistics come from :func:`tagmap.depth.depth_statistics`.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_MIN_DEPTH_M = 0.6


def depth_filter(mean_m: float, median_m: float, min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> str | None:
    """Why a frame is dropped for being too close to what it sees, or None to keep it.

    A frame is dropped when its mean or its median valid depth is under ``min_depth_m``;
    a frame with no valid depth (NaN statistics) is dropped too ("no valid depth").
    """
    if math.isnan(mean_m) or math.isnan(median_m):
        return "no valid depth"
    reasons = []
    if mean_m < min_depth_m:
        reasons.append(f"mean depth {mean_m:.2f} m < {min_depth_m:g} m")
    if median_m < min_depth_m:
        reasons.append(f"median depth {median_m:.2f} m < {min_depth_m:g} m")
    return "; ".join(reasons) or None


def depth_filter_arrays(
    mean_m: np.ndarray, median_m: np.ndarray, min_depth_m: float = DEFAULT_MIN_DEPTH_M
) -> tuple[np.ndarray, list[str | None]]:
    """Vectorised :func:`depth_filter` over frames: ``(keep bool (N,), reasons)``.

    ``reasons[i]`` is None for a kept frame and the same string :func:`depth_filter` gives
    otherwise.
    """
    mean_m = np.asarray(mean_m, dtype=np.float64)
    median_m = np.asarray(median_m, dtype=np.float64)
    if mean_m.shape != median_m.shape:
        raise ValueError(f"mean and median arrays differ in shape: {mean_m.shape} vs {median_m.shape}")
    no_depth = np.isnan(mean_m) | np.isnan(median_m)
    keep = ~no_depth & (mean_m >= min_depth_m) & (median_m >= min_depth_m)
    reasons: list[str | None] = [None] * mean_m.size
    for i in np.flatnonzero(~keep):  # only dropped frames need a message
        reasons[i] = depth_filter(float(mean_m.flat[i]), float(median_m.flat[i]), min_depth_m)
    return keep, reasons
