"""A hand-built ViewpointTable for tests: one camera model for every viewpoint, any column
overridden by a scalar (broadcast) or an array (one value per viewpoint)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from tagmap.viewpoints import ViewpointTable


def viewpoint_table(
    poses: Sequence[np.ndarray] | np.ndarray,
    *,
    fx: Any = 200.0,
    fy: Any = None,
    width: Any = 100,
    height: Any = 100,
    cx: Any = None,
    cy: Any = None,
    near: Any = 0.2,
    far: Any = 4.0,
    depth_mean: Any = 1.0,
    depth_median: Any = None,
    depth_p80: Any = None,
    kept: Any = None,
    filter_reason: Any = None,
    ids: Sequence[str] | None = None,
    image_path: str | Sequence[str] = "img{i}.png",
    depth_grid: Any = None,
) -> ViewpointTable:
    """``len(poses)`` viewpoints (camera-to-world 4x4 poses), ids ``v0, v1, ...``: by default
    100x100 px, fx = fy = 200, the principal point at the centre, near 0.2 m, far 4 m, mean and
    median depth 1 m, p80 = far, all kept. ``image_path`` is a pattern with ``{i}`` or a list."""
    n = len(poses)

    def col(value: Any) -> np.ndarray:
        return np.full(n, value) if np.ndim(value) == 0 else np.asarray(value)

    return ViewpointTable(
        viewpoint_id=list(ids) if ids is not None else [f"v{i}" for i in range(n)],
        image_path=[image_path.format(i=i) for i in range(n)] if isinstance(image_path, str) else list(image_path),
        T_world_cam=np.stack(list(poses)),
        fx=col(fx),
        fy=col(fx if fy is None else fy),
        cx=col(np.asarray(width) / 2 if cx is None else cx),
        cy=col(np.asarray(height) / 2 if cy is None else cy),
        width=col(width),
        height=col(height),
        near_m=col(near),
        far_m=col(far),
        depth_mean_m=col(depth_mean),
        depth_median_m=col(depth_mean if depth_median is None else depth_median),
        depth_p80_m=col(far if depth_p80 is None else depth_p80),
        kept=np.ones(n, bool) if kept is None else np.asarray(kept, bool),
        filter_reason=[None] * n if filter_reason is None else list(filter_reason),
        depth_grid=depth_grid,
    )
