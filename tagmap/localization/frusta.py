"""Frustum geometry every engine shares: near and far planes, the voxel estimate and its refusal,
and surface-aware voting's far ends and band.

A viewpoint votes for the voxels whose centres lie inside its frustum (full pinhole intrinsics,
principal point included, between ``near_m`` and ``min(far_m, far_cap_m)``; docs/conventions.md).
Surface-aware voting (``voting="surface"``, issue 13) keeps, of a viewpoint's frustum voxels,
those whose depth lies in the surface band of the grid cell they project to (``tagmap.surface``:
``[nearest - surface_front_m, farthest + surface_back_m]``); with ``surface_far="grid"`` the
frustum ends behind the farthest surface the grid holds instead of at the far plane. A viewpoint
without a grid (null ``depth_grid``) votes its whole frustum, so a map without the column votes as
the paper does.
"""

from __future__ import annotations

import numpy as np

from tagmap.errors import TagmapError
from tagmap.localization.grid import voxel_centers
from tagmap.localization.options import VotingOptions
from tagmap.surface import farthest_surface, surface_keep
from tagmap.viewpoints import DEFAULT_NEAR_M, ViewpointTable


def effective_planes(viewpoints: ViewpointTable, far_cap_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per viewpoint (near, far) in metres as localization uses them (NaN near -> the default,
    NaN far -> the cap, far capped)."""
    near = viewpoints.near_m.astype(np.float64)
    near = np.where(np.isfinite(near) & (near >= 0), near, DEFAULT_NEAR_M)
    far = viewpoints.far_m.astype(np.float64)
    far = np.where(np.isfinite(far), np.minimum(far, far_cap_m), far_cap_m)
    return near, far


def frustum_voxel_estimate(fx, fy, width, height, near, far, voxel_size_m) -> np.ndarray:
    """Voxels a frustum needs: its volume (w h / (fx fy) (far^3 - near^3) / 3) over a voxel's."""
    far = np.maximum(far, near)
    # float64 before multiplying: int32 width * height wraps (2^30 x 4 = 0) and skipped this guard
    w, h = np.asarray(width, dtype=np.float64), np.asarray(height, dtype=np.float64)
    volume = (w * h) / (np.asarray(fx, dtype=np.float64) * np.asarray(fy, dtype=np.float64)) * (far**3 - near**3) / 3.0
    return volume / voxel_size_m**3


def too_many_voxels(
    viewpoint_id: str, n_more: int, far_m: float, need: float, voxel_size_m: float, max_frustum_voxels: int
) -> TagmapError:
    """The refusal of a frustum over ``max_frustum_voxels`` (and ``n_more`` others), with the three ways out."""
    return TagmapError(
        f"viewpoint {viewpoint_id!r} (and {n_more} more): its frustum to {far_m:.1f} m needs about "
        f"{int(need):,} voxels of {voxel_size_m} m, more than max_frustum_voxels={max_frustum_voxels:,}; lower the "
        "far cap (--far-cap-m), raise --voxel-size-m, or raise --max-frustum-voxels"
    )


def surface_far(viewpoints: ViewpointTable, rows: np.ndarray, far: np.ndarray, voting: VotingOptions) -> np.ndarray:
    """Where the frusta of ``rows`` end under ``voting``: ``far`` (one per row), except, with surface
    voting and ``surface_far="grid"``, behind the farthest surface a viewpoint's grid holds
    (+ ``surface_back_m``, capped by ``far_cap_m``)."""
    out = np.array(far, dtype=np.float64, copy=True)
    if voting.voting != "surface" or voting.surface_far != "grid":
        return out
    for p, r in enumerate(np.asarray(rows, dtype=np.int64).tolist()):
        grid = viewpoints.depth_grid[r]
        if grid is not None:
            top = farthest_surface(grid)
            if np.isfinite(top):
                out[p] = min(voting.far_cap_m, top + voting.surface_back_m)
    return out


def surface_mask(viewpoints: ViewpointTable, r: int, ijk: np.ndarray, voting: VotingOptions) -> np.ndarray | None:
    """Which of viewpoint ``r``'s frustum voxels ``ijk`` (sorted (i, j, k)) lie in its surface band,
    or None when it votes its whole frustum (frustum voting, or no grid)."""
    grid = viewpoints.depth_grid[r] if voting.voting == "surface" else None
    if grid is None or not len(ijk):
        return None
    T = viewpoints.T_world_cam[r]
    cam = (voxel_centers(ijk, voting.voxel_size_m) - T[:3, 3]) @ T[:3, :3]
    return surface_keep(
        cam,
        float(viewpoints.fx[r]),
        float(viewpoints.fy[r]),
        float(viewpoints.cx[r]),
        float(viewpoints.cy[r]),
        int(viewpoints.width[r]),
        int(viewpoints.height[r]),
        grid,
        voting.surface_front_m,
        voting.surface_back_m,
        voting.surface_holes,
    )
