"""The box a map spans (its camera centres, pose graph nodes and published regions) and the
refusal of a point goal too far outside it (docs/llm.md: more than ``MAX_POINT_OUTSIDE_M``)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

MAX_POINT_OUTSIDE_M = 2.0


def map_bounds(camera_centres: np.ndarray, graph_nodes: np.ndarray | None, regions: Iterable[dict]) -> np.ndarray:
    """(2, 3) lo, hi of every finite camera centre, graph node and region box (zeros when none)."""
    parts = [np.asarray(camera_centres, dtype=np.float64).reshape(-1, 3)]
    if graph_nodes is not None:
        parts.append(np.asarray(graph_nodes, dtype=np.float64).reshape(-1, 3))
    for r in regions:
        parts.append(np.array([[r["xmin"], r["ymin"], r["zmin"]], [r["xmax"], r["ymax"], r["zmax"]]], dtype=float))
    pts = np.concatenate(parts)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return np.stack([pts.min(axis=0), pts.max(axis=0)]) if len(pts) else np.zeros((2, 3))


def point_too_far(point: np.ndarray, bounds: np.ndarray, max_m: float = MAX_POINT_OUTSIDE_M) -> dict | None:
    """A ``found: false`` result when ``point`` is more than ``max_m`` outside ``bounds``, else None."""
    outside = float(np.linalg.norm(point - np.clip(point, bounds[0], bounds[1])))
    if outside <= max_m:
        return None
    r = lambda v: [round(float(x), 6) for x in v]  # noqa: E731
    return {
        "found": False,
        "target": r(point),
        "message": f"point {r(point)} is {outside:.1f} m outside the map (its cameras, pose graph and regions span "
        f"{r(bounds[0])} to {r(bounds[1])}); a point goal may be at most {max_m:g} m outside it: give a point in "
        "the map, or a region id",
    }
