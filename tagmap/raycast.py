"""Ray casting against a triangle mesh (open3d ``RaycastingScene``): the one place that builds a
scene from vertex and triangle arrays and tests straight segments for collisions. Used by the
pose graph, the depth statistics, the evaluation's grid graph, the ScanNet simulation and the
procedural renderer."""

from __future__ import annotations

import numpy as np


def raycasting_scene(vertices: np.ndarray, triangles: np.ndarray):
    """An open3d ``t.geometry.RaycastingScene`` holding one mesh (float32 vertices, uint32 indices)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
    )
    return scene


def segments_free(
    scene,
    starts: np.ndarray,
    ends: np.ndarray,
    start_tolerance_m: float = 0.0,
    end_tolerance_m: float = 0.0,
    batch: int = 1_000_000,
) -> np.ndarray:
    """(k,) bool: True where the segment ``starts[i] -> ends[i]`` crosses no triangle.

    Hits within ``start_tolerance_m`` of the start or ``end_tolerance_m`` of the end do not block
    (a camera or a box face may sit on a surface); segments no longer than the two tolerances
    together are free. Rays are cast in batches of ``batch``.
    """
    import open3d as o3d

    n, todo, u, origin, span = trimmed_segments(starts, ends, start_tolerance_m, end_tolerance_m)
    free = np.ones(n, dtype=bool)
    for s in range(0, len(todo), batch):
        part = slice(s, s + batch)
        rays = np.concatenate([origin[part], u[part]], axis=1).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        free[todo[part]] = ~(t_hit < span[part])
    return free


def trimmed_segments(
    starts: np.ndarray, ends: np.ndarray, start_tolerance_m: float, end_tolerance_m: float
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The segments ``starts[i] -> ends[i]`` with ``start_tolerance_m`` cut off their start and
    ``end_tolerance_m`` off their end, as both free-segment tests see them: how many segments there
    are, the indices of those longer than the two tolerances together, and for those their unit
    directions (m, 3), trimmed starts (m, 3) and trimmed lengths (m,)."""
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
    d = ends - starts
    length = np.linalg.norm(d, axis=1)
    todo = np.flatnonzero(length > start_tolerance_m + end_tolerance_m)
    u = d[todo] / length[todo, None]
    return (
        len(starts),
        todo,
        u,
        starts[todo] + u * start_tolerance_m,
        length[todo] - start_tolerance_m - end_tolerance_m,
    )
