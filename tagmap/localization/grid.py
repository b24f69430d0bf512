"""The global voxel grid of localization: voxel keys and voxel centres.

The grid is global and anchored at the world origin: voxel ``(i, j, k)`` has its centre at
``((i, j, k) + 0.5) * voxel_size_m``, so the result of a tag does not depend on which other tags
or viewpoints were localized with it. Voxel indices are packed into one int64 key each.
"""

from __future__ import annotations

import numpy as np

from tagmap.errors import TagmapError

# Voxel keys pack (i + BIAS, j + BIAS, k + BIAS) into 21 bits each of one int64.
_BITS = 21
_BIAS = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(n, 3) integer voxel indices -> int64 keys, monotone in lexicographic (i, j, k) order."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.size and (ijk.min() < -_BIAS or ijk.max() >= _BIAS):
        raise TagmapError(
            f"voxel index {int(np.abs(ijk).max())} exceeds the grid's range (+-{_BIAS}); the scene is too far "
            "from the world origin for this voxel size: raise --voxel-size-m or recentre the poses"
        )
    b = ijk + _BIAS
    return (b[:, 0] << (2 * _BITS)) | (b[:, 1] << _BITS) | b[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """int64 keys -> (n, 3) int64 voxel indices."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _BIAS


def voxel_centers(ijk: np.ndarray, voxel_size_m: float) -> np.ndarray:
    return (np.asarray(ijk, dtype=np.float64) + 0.5) * voxel_size_m
