"""The global voxel grid of localization: voxel keys, voxel centres and DBSCAN's ball on the grid.

The grid is global and anchored at the world origin: voxel ``(i, j, k)`` has its centre at
``((i, j, k) + 0.5) * voxel_size_m``, so the result of a tag does not depend on which other tags
or viewpoints were localized with it. Voxel indices are packed into one int64 key each.
``neighbour_offsets(eps_cells)`` is the ball every DBSCAN of the package uses.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from tagmap.errors import TagmapError

# Voxel keys pack (i + BIAS, j + BIAS, k + BIAS) into 21 bits each of one int64.
KEY_BITS = 21
_BIAS = 1 << (KEY_BITS - 1)
_MASK = (1 << KEY_BITS) - 1


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(n, 3) integer voxel indices -> int64 keys, monotone in lexicographic (i, j, k) order."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.size and (ijk.min() < -_BIAS or ijk.max() >= _BIAS):
        raise TagmapError(
            f"voxel index {int(np.abs(ijk).max())} exceeds the grid's range (+-{_BIAS}); the scene is too far "
            "from the world origin for this voxel size: raise --voxel-size-m or recentre the poses"
        )
    b = ijk + _BIAS
    return (b[:, 0] << (2 * KEY_BITS)) | (b[:, 1] << KEY_BITS) | b[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """int64 keys -> (n, 3) int64 voxel indices."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> (2 * KEY_BITS)) & _MASK, (keys >> KEY_BITS) & _MASK, keys & _MASK], axis=1) - _BIAS


def voxel_centers(ijk: np.ndarray, voxel_size_m: float) -> np.ndarray:
    return (np.asarray(ijk, dtype=np.float64) + 0.5) * voxel_size_m


# Relative tolerance of "distance <= eps" on the integer grid: voxel-centre distances are exact
# multiples of the voxel size, and this keeps eps = 2 voxels from flipping on float rounding.
EPS_RTOL = 1e-9


def ball_radius(eps_cells: float) -> int:
    """The largest integer offset along one axis within ``eps_cells`` (the grid margin DBSCAN needs)."""
    return int(math.floor(eps_cells * (1 + EPS_RTOL)))


@functools.lru_cache(maxsize=32)
def _offsets(eps_cells: float) -> np.ndarray:
    r = ball_radius(eps_cells)
    g = np.arange(-r, r + 1)
    d = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    d = d[(d**2).sum(1) <= eps_cells**2 * (1 + EPS_RTOL)]
    d.setflags(write=False)
    return d


def neighbour_offsets(eps_cells: float) -> np.ndarray:
    """Integer offsets d with |d| <= eps_cells (the zero offset included), (m, 3) int64, read-only."""
    return _offsets(float(eps_cells))
