"""Frustum voxels: which global-grid voxel centres lie in each viewpoint's viewing frustum.

A viewpoint votes for the voxels whose centres lie inside its frustum (full pinhole intrinsics,
principal point included, between ``near_m`` and ``min(far_m, far_cap_m)``). Each viewpoint's
frustum voxels are computed once (cells of the frustum's bounding box, tested vectorised) and
shared by every tag it saw.

Surface-aware voting (``voting="surface"``, issue 13) keeps, of a viewpoint's frustum voxels,
those whose depth lies in the surface band of the grid cell they project to (``tagmap.surface``:
``[nearest - surface_front_m, farthest + surface_back_m]``); with ``surface_far="grid"`` the
frustum ends behind the farthest surface the grid holds instead of at the far plane. A viewpoint
without a grid (null ``depth_grid``) votes its whole frustum, so a map without the column votes as
the paper does.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from tagmap.errors import TagmapError
from tagmap.localization.grid import pack_keys, unpack_keys, voxel_centers
from tagmap.localization.options import LocalizationOptions
from tagmap.surface import farthest_surface, surface_keep
from tagmap.viewpoints import DEFAULT_NEAR_M, ViewpointTable

# Cells tested at once when enumerating a frustum's bounding box (bounds temporary memory).
_CHUNK_CELLS = 1 << 20


def effective_planes(viewpoints: ViewpointTable, params: LocalizationOptions) -> tuple[np.ndarray, np.ndarray]:
    """Per viewpoint (near, far) in metres as localization uses them."""
    near = viewpoints.near_m.astype(np.float64)
    near = np.where(np.isfinite(near) & (near >= 0), near, DEFAULT_NEAR_M)
    far = viewpoints.far_m.astype(np.float64)
    far = np.where(np.isfinite(far), np.minimum(far, params.far_cap_m), params.far_cap_m)
    return near, far


def frustum_voxel_estimate(fx, fy, width, height, near, far, voxel_size_m) -> np.ndarray:
    """Voxels a frustum needs: its volume (w h / (fx fy) (far^3 - near^3) / 3) over a voxel's."""
    far = np.maximum(far, near)
    # float64 before multiplying: int32 width * height wraps (2^30 x 4 = 0) and skipped this guard
    w, h = np.asarray(width, dtype=np.float64), np.asarray(height, dtype=np.float64)
    volume = (w * h) / (np.asarray(fx, dtype=np.float64) * np.asarray(fy, dtype=np.float64)) * (far**3 - near**3) / 3.0
    return volume / voxel_size_m**3


def frustum_voxel_ijk(
    T_world_cam: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float,
    far: float,
    voxel_size_m: float,
) -> np.ndarray:
    """(n, 3) indices of the global-grid voxels whose centres lie in one frustum, sorted (i, j, k).

    A centre X is inside when, with ``X_cam = R^T (X - t)``: ``near <= z <= far``,
    ``0 <= fx x / z + cx <= width`` and ``0 <= fy y / z + cy <= height``. Only the cells of the
    frustum's bounding box are tested, a slab of cells at a time.
    """
    s = float(voxel_size_m)
    if not (far > near):
        return np.zeros((0, 3), dtype=np.int64)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    px = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=np.float64)
    rays = np.column_stack([(px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy, np.ones(4)])
    corners_cam = np.concatenate([rays * near, rays * far])
    corners = corners_cam @ R.T + t
    lo = np.ceil(corners.min(0) / s - 0.5).astype(np.int64)
    hi = np.floor(corners.max(0) / s - 0.5).astype(np.int64)
    if np.any(hi < lo):
        return np.zeros((0, 3), dtype=np.int64)
    Rt = R.T
    # camera coordinates of cell centres, separable per axis:
    # X_cam = Rt[:, 0] cx_i + Rt[:, 1] cy_j + Rt[:, 2] cz_k - Rt t
    ci = (np.arange(lo[0], hi[0] + 1) + 0.5) * s
    cj = (np.arange(lo[1], hi[1] + 1) + 0.5) * s
    ck = (np.arange(lo[2], hi[2] + 1) + 0.5) * s
    offset = -Rt @ t
    nj, nk = len(cj), len(ck)
    slab = max(1, _CHUNK_CELLS // max(1, nj * nk))
    parts = []
    for a in range(0, len(ci), slab):
        ii = ci[a : a + slab]
        cam = [
            Rt[r, 0] * ii[:, None, None] + Rt[r, 1] * cj[None, :, None] + Rt[r, 2] * ck[None, None, :] + offset[r]
            for r in range(3)
        ]
        x, y, z = cam
        inside = (z >= near) & (z <= far)
        u = fx * x + cx * z
        inside &= (u >= 0) & (u <= width * z)
        v = fy * y + cy * z
        inside &= (v >= 0) & (v <= height * z)
        idx = np.nonzero(inside)
        if len(idx[0]):
            parts.append(np.column_stack([idx[0] + lo[0] + a, idx[1] + lo[1], idx[2] + lo[2]]))
    if not parts:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(parts).astype(np.int64)


@dataclass
class FrustumVoxels:
    """Frustum voxels of a set of viewpoints, computed once and shared by every tag.

    ``voxel_keys`` are the sorted unique keys of all frusta (the compact voxel ids index it);
    ``ids_of[row]`` are a viewpoint's compact voxel ids (sorted).
    """

    voxel_size_m: float
    voxel_keys: np.ndarray
    voxel_ijk: np.ndarray
    ids_of: dict[int, np.ndarray] = field(default_factory=dict)
    voting_key: tuple = ()  # the options the voxels depend on (``voting_key(params)``)
    _seen: np.ndarray | None = field(default=None, repr=False)

    def seen_counts(self) -> np.ndarray:
        """Per voxel id, how many of the computed viewpoints vote it (``score="ratio"``)."""
        if self._seen is None:
            parts = list(self.ids_of.values())
            ids = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
            self._seen = np.bincount(ids, minlength=len(self.voxel_keys))
        return self._seen

    @classmethod
    def compute(
        cls, viewpoints: ViewpointTable, rows: Iterable[int], params: LocalizationOptions, progress: bool = False
    ) -> FrustumVoxels:
        rows = np.unique(np.asarray(list(rows), dtype=np.int64))
        near, far = effective_planes(viewpoints, params)
        s = params.voxel_size_m
        need = frustum_voxel_estimate(
            viewpoints.fx[rows],
            viewpoints.fy[rows],
            viewpoints.width[rows],
            viewpoints.height[rows],
            near[rows],
            far[rows],
            s,
        )
        too_big = np.flatnonzero(need > params.max_frustum_voxels)
        if len(too_big):
            r = rows[too_big[0]]
            raise TagmapError(
                f"viewpoint {viewpoints.viewpoint_id[r]!r} (and {len(too_big) - 1} more): its frustum to "
                f"{far[r]:.1f} m needs about {int(need[too_big[0]]):,} voxels of {s} m, more than "
                f"max_frustum_voxels={params.max_frustum_voxels:,}; lower the far cap (--far-cap-m), raise "
                "--voxel-size-m, or raise --max-frustum-voxels"
            )
        keys_per_row = []
        iterator: Iterable[int] = rows
        if progress:
            from tqdm import tqdm

            iterator = tqdm(rows, desc="frustum voxels", unit="view", file=sys.stderr)
        surface = params.voting == "surface"
        for r in iterator:
            grid = viewpoints.depth_grid[r] if surface else None
            far_r = far[r]
            if grid is not None and params.surface_far == "grid":
                top = farthest_surface(grid)
                if np.isfinite(top):
                    far_r = min(params.far_cap_m, top + params.surface_back_m)
            ijk = frustum_voxel_ijk(
                viewpoints.T_world_cam[r],
                viewpoints.fx[r],
                viewpoints.fy[r],
                viewpoints.cx[r],
                viewpoints.cy[r],
                int(viewpoints.width[r]),
                int(viewpoints.height[r]),
                near[r],
                far_r,
                s,
            )
            if grid is not None and len(ijk):
                ijk = ijk[_surface_mask(viewpoints, int(r), ijk, s, grid, params)]
            keys_per_row.append(pack_keys(ijk))
        lengths = np.array([len(k) for k in keys_per_row], dtype=np.int64)
        all_keys = np.concatenate(keys_per_row) if keys_per_row else np.zeros(0, dtype=np.int64)
        voxel_keys, inverse = np.unique(all_keys, return_inverse=True)
        inverse = inverse.astype(np.int32 if len(voxel_keys) < 2**31 else np.int64)
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        ids_of = {int(r): inverse[bounds[i] : bounds[i + 1]] for i, r in enumerate(rows)}
        return cls(s, voxel_keys, unpack_keys(voxel_keys), ids_of, voting_key(params))

    def nbytes(self) -> int:
        return self.voxel_keys.nbytes + self.voxel_ijk.nbytes + sum(a.nbytes for a in self.ids_of.values())


def voting_key(params: LocalizationOptions) -> tuple:
    """The options that decide which voxels a viewpoint votes (frusta computed with other values
    cannot be reused)."""
    key: tuple = (params.voxel_size_m, params.far_cap_m, params.voting)
    if params.voting == "surface":
        key += (params.surface_front_m, params.surface_back_m, params.surface_holes, params.surface_far)
    return key


def _surface_mask(
    viewpoints: ViewpointTable, r: int, ijk: np.ndarray, s: float, grid: bytes, params: LocalizationOptions
) -> np.ndarray:
    """Which of a viewpoint's frustum voxels lie in its surface band (``tagmap.surface``)."""
    T = viewpoints.T_world_cam[r]
    cam = (voxel_centers(ijk, s) - T[:3, 3]) @ T[:3, :3]
    return surface_keep(
        cam,
        float(viewpoints.fx[r]),
        float(viewpoints.fy[r]),
        float(viewpoints.cx[r]),
        float(viewpoints.cy[r]),
        int(viewpoints.width[r]),
        int(viewpoints.height[r]),
        grid,
        params.surface_front_m,
        params.surface_back_m,
        params.surface_holes,
    )
