"""Exact DBSCAN on a dense occupancy grid (the fast localization path, issue 12).

``dbscan_grid`` labels the occupied cells of a 3D bool grid as ``sklearn.cluster.DBSCAN`` (and the
reference ``clustering.grid_dbscan``) label the cells' centres, numbering included: neighbour
counts by separable shifted sums, core cells joined by ``scipy.ndimage.label`` (with *bridge
cells* for the 33-cell ball of eps = 2 voxels, the paper's 0.4 m at 0.2 m), border cells given the
lowest label among their core neighbours. Neighbourhoods it does not cover (eps below 1 or at
least sqrt 5 voxels) are labelled slab by slab through ``clustering.grid_dbscan`` on the occupied
cells in raster order (the same labels, slower).
Only ``scipy.ndimage`` is imported on the covered path (no scipy.sparse, no scikit-learn).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from tagmap.localization.clustering import grid_dbscan
from tagmap.localization.grid import neighbour_offsets


@functools.lru_cache(maxsize=16)
def _ball(eps_cells: float) -> tuple[np.ndarray, str]:
    """(the offsets of ``grid.neighbour_offsets``, the kind of grid labelling that covers them)."""
    d = neighbour_offsets(eps_cells)
    return d, _ball_kind(d)


def _ball_kind(offsets: np.ndarray) -> str:
    """'cube' (offsets within the 3x3x3 cube), 'ball33' (the full cube plus +-2 on one axis: eps
    in [2, sqrt 5) cells) or 'other' (no exact grid labelling here)."""
    r = int(np.abs(offsets).max()) if len(offsets) else 0
    if r <= 1:
        return "cube" if len(offsets) > 1 else "other"
    if len(offsets) == 33 and r == 2:
        far = offsets[np.abs(offsets).max(axis=1) == 2]
        if np.all(np.count_nonzero(far, axis=1) == 1):
            return "ball33"
    return "other"


def _neighbour_counts(occ: np.ndarray, offsets: np.ndarray, strides: tuple[int, int, int]) -> np.ndarray:
    """Per flat cell the occupied cells at ``offsets`` (exact at cells at least r from the faces).

    When the offsets hold the whole 3x3x3 cube it is summed separably (2 shifted adds per axis),
    then the remaining offsets one shifted add each (12 adds for the 33-cell ball)."""
    n = occ.size
    dtype = np.uint8 if len(offsets) < 255 else np.uint16
    o = occ.reshape(-1).view(np.uint8) if occ.dtype == bool else occ.reshape(-1).astype(np.uint8)
    in_cube = np.all(np.abs(offsets) <= 1, axis=1)
    if in_cube.sum() == 27:
        c: Any = o.astype(dtype)
        for st in strides[::-1]:
            nxt = c.copy()
            nxt[st : n - st] += c[: n - 2 * st]
            nxt[st : n - st] += c[2 * st :]
            c = nxt
        rest = offsets[~in_cube]
    else:
        c = np.zeros(n, dtype=dtype)
        rest = offsets
    flat = rest @ np.asarray(strides, dtype=np.int64)
    m = int(np.abs(flat).max()) if len(flat) else 0
    if m:
        target: Any = c[m : n - m]
        for f in flat.tolist():
            target += o[m + f : n - m + f]
    return c


def dbscan_grid(occ: np.ndarray, eps_cells: float, min_samples: int) -> tuple[np.ndarray, int]:
    """DBSCAN of the occupied cells of ``occ`` (bool 3D, with at least ``r`` = floor(eps) empty
    cells on every side): an int32 label grid (0 = not in a cluster, 1..n) and n.

    A 4D ``occ`` is a stack of independent 3D grids (slabs, each with its ``r`` empty cells on
    every side): each slab is clustered on its own, the labels numbered slab after slab (slab 0's
    clusters 1..n0, slab 1's n0+1.., each slab's in its own raster order): one pass for many cuts.

    Labels equal scikit-learn's ``DBSCAN(eps, min_samples)`` on the occupied cells listed in
    C (i, j, k) order, plus one. A neighbourhood this grid method does not cover (``eps_cells``
    below 1 or at least sqrt 5) is labelled through ``clustering.grid_dbscan`` (``_dbscan_points``).

    Why it is exact:
    - neighbours are the cells at the integer offsets d with |d| <= eps (the ball, self included),
      so "core" = at least ``min_samples`` occupied cells in the ball: counted by shifted sums;
    - clusters are the connected components of core cells under "offset in the ball".
      For a ball inside the 3x3x3 cube that is ``ndimage.label`` with the ball as structure.
      For eps in [2, sqrt 5) cells (33 cells: the cube plus +-2 e_a) add a *bridge* cell at
      x + e_a wherever x and x + 2 e_a are both core, and label core + bridges with the full cube.
      Every cube neighbour y of a bridge b = x + e_a is a ball neighbour of x or of x + 2 e_a
      (y_a - x_a in {0, 1, 2}: <= 1 -> cube of x, = 2 -> cube of x + 2 e_a), and two cube-adjacent
      bridges have ends in each other's cube, so bridges join only cells the ball joins, and
      they join every +-2 e_a pair; bridge cells themselves are not points;
    - numbering: ``ndimage.label`` numbers components by their first cell in raster order (checked
      below, else renumbered); a bridge x + e_a comes after its core end x, so each component's
      first cell is a core cell: the order of first core points, scikit-learn's order;
    - a non-core occupied cell with core cells in its ball is a border point of the cluster with
      the lowest label among them (scikit-learn expands clusters in label order and a border
      point keeps the first label it gets).
    """
    from scipy import ndimage

    offsets, kind = _ball(float(eps_cells))
    if occ.ndim not in (3, 4):
        raise ValueError("dbscan_grid: occ must be 3D (or 4D: a stack of 3D grids)")
    if kind == "other":
        return _dbscan_points(occ, eps_cells, min_samples)
    shape = occ.shape
    strides = (shape[-2] * shape[-1], shape[-1], 1)
    occ_f = occ.reshape(-1)
    cnt = _neighbour_counts(occ, offsets, strides)
    core = occ_f & (cnt >= min_samples)
    if not core.any():
        return np.zeros(shape, dtype=np.int32), 0
    structure: np.ndarray
    if kind == "cube":
        structure = np.zeros((3, 3, 3), dtype=bool)
        structure[tuple((offsets + 1).T)] = True
        to_label = core
    else:
        structure = np.ones((3, 3, 3), dtype=bool)
        n = core.size
        to_label = core.copy()
        for st in strides:
            to_label[st : n - st] |= core[: n - 2 * st] & core[2 * st :]
    if occ.ndim == 4:  # no connection between slabs: the 3D structure as the middle of a 4D one
        structure4 = np.zeros((3, 3, 3, 3), dtype=bool)
        structure4[1] = structure
        structure = structure4
    lab, n_lab = ndimage.label(to_label.reshape(shape), structure=structure)
    lab = lab.reshape(-1)
    core_idx = np.flatnonzero(core)
    core_lab = lab[core_idx]
    # raster-order numbering of first core points: the running maximum rises by at most 1
    run = np.maximum.accumulate(core_lab)
    if core_lab[0] != 1 or np.any(np.diff(run) > 1) or run[-1] != n_lab:
        uniq, first = np.unique(core_lab, return_index=True)
        rank = np.empty(int(uniq.max()) + 1, dtype=np.int32)
        rank[uniq[np.argsort(first, kind="stable")]] = np.arange(1, len(uniq) + 1, dtype=np.int32)
        core_lab = rank[core_lab]
        n_lab = len(uniq)
    out = np.zeros(occ.size, dtype=np.int32)
    out[core_idx] = core_lab
    border = np.flatnonzero(occ_f & ~core)
    if len(border):
        flat_off = offsets @ np.asarray(strides, dtype=np.int64)
        nb = out[border[:, None] + flat_off[None, :]]
        big = np.iinfo(np.int32).max
        nb[nb == 0] = big
        best = nb.min(axis=1)
        ok = best != big
        out[border[ok]] = best[ok]
    return out.reshape(shape), int(n_lab)


def _dbscan_points(occ: np.ndarray, eps_cells: float, min_samples: int) -> tuple[np.ndarray, int]:
    """``dbscan_grid``'s result through ``clustering.grid_dbscan`` on each slab's occupied cells (in
    raster order, so the numbering is the same), for the neighbourhoods the grid method does not cover."""
    slabs = occ.reshape((-1, *occ.shape[-3:]))
    out = np.zeros(slabs.shape, dtype=np.int32)
    n = 0
    for j, slab in enumerate(slabs):
        pts = np.argwhere(slab)  # C order = (i, j, k) order
        lab = grid_dbscan(pts, eps_cells, min_samples)
        out[j][tuple(pts.T)] = np.where(lab >= 0, lab + 1 + n, 0)
        n += int(lab.max()) + 1 if len(lab) else 0
    return out.reshape(occ.shape), n


def occupied_box(occ: np.ndarray) -> tuple[slice, ...] | None:
    """The bounding box of the True cells of a 3D bool array as slices (None if there are none)."""
    out = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(occ.any(axis=other))
        if len(hit) == 0:
            return None
        out.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(out)
