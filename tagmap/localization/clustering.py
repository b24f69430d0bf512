"""DBSCAN on the voxel grid: an exact grid equivalent of scikit-learn's DBSCAN.

``grid_dbscan`` gives the same labels, in the same order, as ``sklearn.cluster.DBSCAN`` on the
voxel centres (the tests prove it); ``multi_level_dbscan`` clusters the vote levels of one tag in
one dense pass.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from tagmap.localization.grid import KEY_BITS, neighbour_offsets, pack_keys

# Largest dense lookup grid grid_dbscan allocates; beyond it, sorted-key lookup is used.
_DENSE_CELLS = 1 << 23


def _neighbour_table(ijk: np.ndarray, offsets: np.ndarray, dense_limit: int) -> np.ndarray:
    """(n, m) index of each point's neighbour at each offset, -1 where there is none.

    Small extents use a dense lookup grid (one gather); large ones binary search sorted keys.
    """
    n = len(ijk)
    r = int(np.abs(offsets).max()) if len(offsets) else 0
    lo = ijk.min(0) - r
    shape = ijk.max(0) + r - lo + 1
    if int(np.prod(shape)) <= dense_limit:
        strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
        grid = np.full(int(np.prod(shape)), -1, dtype=np.int32 if n < 2**31 else np.int64)
        lin = (ijk - lo) @ strides
        grid[lin] = np.arange(n)
        return grid[lin[:, None] + (offsets @ strides)[None, :]]
    keys = pack_keys(ijk)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    off_keys = (offsets[:, 0] << (2 * KEY_BITS)) + (offsets[:, 1] << KEY_BITS) + offsets[:, 2]
    q = keys[:, None] + off_keys[None, :]
    pos = np.minimum(np.searchsorted(sorted_keys, q), n - 1)
    return np.where(sorted_keys[pos] == q, order[pos], -1)


def grid_dbscan(ijk: np.ndarray, eps_cells: float, min_samples: int, dense_limit: int = _DENSE_CELLS) -> np.ndarray:
    """DBSCAN of points on an integer grid; the same labels as scikit-learn's DBSCAN.

    ``ijk`` are (n, 3) integer cells (unique); neighbours are cells within ``eps_cells`` (distance
    <= eps, the point itself included, as in scikit-learn). Core points have >= ``min_samples``
    neighbours; clusters are the connected components of core points. Like scikit-learn's
    expansion, clusters are numbered by their lowest-index core point and a border point joins
    the lowest-numbered cluster among its core neighbours. Noise is -1.

    When the points' bounding box (padded by eps) has at most ``dense_limit`` cells, the work is
    done on a dense occupancy grid (shifted sums count neighbours; ``scipy.ndimage.label`` joins
    core cells within the 3x3x3 cube, and the ball's offsets outside the cube merge those
    components); else through an explicit neighbour table.
    """
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    n = len(ijk)
    if n == 0:
        return np.full(0, -1, dtype=np.int64)
    offsets = neighbour_offsets(eps_cells)
    r = int(np.abs(offsets).max())
    lo = ijk.min(0) - r
    shape = ijk.max(0) + r - lo + 1
    if int(np.prod(shape)) <= dense_limit:
        return _dbscan_dense(ijk - lo, (int(shape[0]), int(shape[1]), int(shape[2])), offsets, r, min_samples)
    return _dbscan_gather(ijk, eps_cells, min_samples, dense_limit)


def _number_clusters(labels_of_core: np.ndarray, core_idx: np.ndarray, n: int) -> np.ndarray:
    """Per point label: clusters renumbered 0.. by their lowest core point index; -1 elsewhere."""
    labels = np.full(n, -1, dtype=np.int64)
    uniq, first = np.unique(labels_of_core, return_index=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(core_idx[first], kind="stable")] = np.arange(len(uniq))
    labels[core_idx] = rank[np.searchsorted(uniq, labels_of_core)]
    return labels


def _forward(offsets: np.ndarray) -> np.ndarray:
    """The offsets that are lexicographically positive (one of each +-d pair)."""
    return offsets[
        (offsets[:, 0] > 0)
        | ((offsets[:, 0] == 0) & ((offsets[:, 1] > 0) | ((offsets[:, 1] == 0) & (offsets[:, 2] > 0))))
    ]


def _dbscan_dense(
    local: np.ndarray, shape: tuple[int, int, int], offsets: np.ndarray, r: int, min_samples: int
) -> np.ndarray:
    """grid_dbscan on a dense grid; ``local`` are cells at least ``r`` from the grid's faces."""
    return _dbscan_dense_layers(local, np.ones((1, len(local)), dtype=bool), shape, offsets, r, min_samples)[0]


def _ball_counts(occ: np.ndarray, offsets: np.ndarray, strides: np.ndarray, m: int) -> np.ndarray:
    """Per flat cell, the occupied cells at ``offsets`` (valid at cells at least r from the faces).

    The ball is split into runs along the last axis: for each (di, dj) a run of half-width
    h = max |dk|; run sums W_h are built once per h, then one shifted add per (di, dj) column
    (16 adds instead of 33 for eps = 2 cells).
    """
    total = len(occ)
    dtype = np.uint8 if len(offsets) < 255 else np.uint16
    columns: dict[tuple[int, int], int] = {}
    for di, dj, dk in offsets.tolist():
        columns[(di, dj)] = max(columns.get((di, dj), 0), abs(dk))
    runs: dict[int, np.ndarray] = {0: occ.astype(dtype)}
    for h in range(1, max(columns.values()) + 1):
        w = runs[h - 1].copy()
        w[h : total - h] += occ[2 * h :]  # + cell at +h
        w[h : total - h] += occ[: total - 2 * h]  # + cell at -h
        runs[h] = w
    count: np.ndarray = np.zeros(total, dtype=dtype)
    target: np.ndarray = count[m : total - m]
    for (di, dj), h in columns.items():
        o = int(di * strides[0] + dj * strides[1])
        target += runs[h][m + o : total - m + o]
    return count


def _dbscan_dense_layers(
    local: np.ndarray, member: np.ndarray, shape: tuple[int, int, int], offsets: np.ndarray, r: int, min_samples: int
) -> np.ndarray:
    """DBSCAN of several point subsets (layers) of the same cells at once, on one dense 4D grid.

    ``member[l, p]`` says whether cell ``local[p]`` belongs to layer ``l``. Returns (L, n) labels,
    each row what ``grid_dbscan(local[member[l]])`` gives (placed back at the member cells; -1 at
    non-members). Layers never connect: offsets act on the three spatial axes only.
    """
    n_layers, n = member.shape
    cells = shape[0] * shape[1] * shape[2]
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    lin = local @ strides
    layer_of, point_of = np.nonzero(member)  # sorted by layer, then point index
    flat = layer_of * cells + lin[point_of]
    total = n_layers * cells
    # Shifts act on the flat array: every member cell lies at least r cells from its layer's
    # faces, so at member cells a flat offset is exactly the spatial offset (what wraps around
    # rows or layers only lands on cells whose counts and labels are never read or are empty).
    flat_offsets = offsets @ strides
    m = int(np.abs(flat_offsets).max())
    occ = np.zeros(total, dtype=np.uint8)
    occ[flat] = 1
    count = _ball_counts(occ, offsets, strides, m)
    is_core = count[flat] >= min_samples
    labels = np.full((n_layers, n), -1, dtype=np.int64)
    if not is_core.any():
        return labels
    in_cube = np.all(np.abs(offsets) <= 1, axis=1)
    structure = np.zeros((3, 3, 3), dtype=bool)
    cube = offsets[in_cube] + 1
    structure[cube[:, 0], cube[:, 1], cube[:, 2]] = True
    # label core cells within the 3x3x3 structure, each layer on the bounding box of its core
    core_entries = np.flatnonzero(is_core)
    core_layer = layer_of[core_entries]
    core_local = local[point_of[core_entries]]
    lab = np.zeros(total, dtype=np.int32)
    n_lab = 0
    bounds = np.searchsorted(core_layer, np.arange(n_layers + 1))
    for layer in range(n_layers):
        a, b = bounds[layer], bounds[layer + 1]
        if a == b:
            continue
        cl = core_local[a:b]
        lo3 = cl.min(0)
        box = np.zeros(tuple(cl.max(0) - lo3 + 1), dtype=bool)
        box[cl[:, 0] - lo3[0], cl[:, 1] - lo3[1], cl[:, 2] - lo3[2]] = True
        sub, k = ndimage.label(box, structure=structure)
        lab[flat[core_entries[a:b]]] = sub[cl[:, 0] - lo3[0], cl[:, 1] - lo3[1], cl[:, 2] - lo3[2]] + n_lab
        n_lab += k
    comp = np.arange(n_lab + 1)
    # ball offsets beyond the cube (e.g. (2, 0, 0) for eps = 2 cells) merge cube components
    outer = _forward(offsets[~in_cube]) @ strides
    if len(outer):
        a_lab = lab[flat[core_entries]]
        b_lab = lab[flat[core_entries][:, None] + outer[None, :]]
        hit = (b_lab > 0) & (b_lab != a_lab[:, None])
        if hit.any():
            e = np.unique(np.stack([np.broadcast_to(a_lab[:, None], b_lab.shape)[hit], b_lab[hit]], axis=1), axis=0)
            from scipy.sparse import coo_matrix  # imported here: the fast path does without scipy.sparse
            from scipy.sparse.csgraph import connected_components

            graph = coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n_lab + 1, n_lab + 1))
            _, comp = connected_components(graph, directed=True, connection="weak")
    lab_flat = lab
    # clusters numbered by their lowest core point index within the layer; since entries are
    # sorted by (layer, point) and components never span layers, one global numbering does it
    comp_of_core = comp[lab_flat[flat[core_entries]]]
    entry_label = _number_clusters(comp_of_core, core_entries, len(flat))
    # border entries: the lowest cluster label among their core neighbours
    big = np.iinfo(np.int64).max
    non_core = np.flatnonzero(~is_core)
    if len(non_core):
        cluster_of_comp = np.full(int(comp.max()) + 1, big, dtype=np.int64)
        cluster_of_comp[comp_of_core] = entry_label[core_entries]
        cluster_of_lab = cluster_of_comp[comp]
        cluster_of_lab[0] = big
        nb = lab_flat[flat[non_core][:, None] + flat_offsets[None, :]]
        best = cluster_of_lab[nb].min(axis=1)
        ok = best != big
        entry_label[non_core[ok]] = best[ok]
    # per layer, number clusters from 0
    first_label = np.full(n_layers, 0, dtype=np.int64)
    has = entry_label >= 0
    if has.any():
        lay = layer_of[has]
        mins = np.full(n_layers, big, dtype=np.int64)
        np.minimum.at(mins, lay, entry_label[has])
        first_label = np.where(mins == big, 0, mins)
        entry_label[has] -= first_label[lay]
    labels[layer_of, point_of] = entry_label
    return labels


def multi_level_dbscan(
    ijk: np.ndarray, member: np.ndarray, eps_cells: float, min_samples: int, dense_limit: int = _DENSE_CELLS
) -> np.ndarray:
    """(L, n) labels: row l is ``grid_dbscan(ijk[member[l]])`` placed at the member points (-1 elsewhere).

    All layers (vote levels of one tag) are clustered in one dense 4D pass when it fits in
    ``dense_limit`` cells, else layer by layer.
    """
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    member = np.asarray(member, dtype=bool)
    n_layers, n = member.shape
    labels = np.full((n_layers, n), -1, dtype=np.int64)
    if n == 0:
        return labels
    offsets = neighbour_offsets(eps_cells)
    r = int(np.abs(offsets).max())
    lo = ijk.min(0) - r
    shape = ijk.max(0) + r - lo + 1
    if n_layers * int(np.prod(shape)) <= dense_limit:
        dims = (int(shape[0]), int(shape[1]), int(shape[2]))
        return _dbscan_dense_layers(ijk - lo, member, dims, offsets, r, min_samples)
    for layer in range(n_layers):
        idx = np.flatnonzero(member[layer])
        labels[layer, idx] = grid_dbscan(ijk[idx], eps_cells, min_samples, dense_limit)
    return labels


def _dbscan_gather(ijk: np.ndarray, eps_cells: float, min_samples: int, dense_limit: int) -> np.ndarray:
    """grid_dbscan through an explicit (n, m) neighbour table and a sparse core-core graph."""
    n = len(ijk)
    labels = np.full(n, -1, dtype=np.int64)
    offsets = neighbour_offsets(eps_cells)
    nbr = _neighbour_table(ijk, offsets, dense_limit)
    core = np.count_nonzero(nbr >= 0, axis=1) >= min_samples
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    # core-core edges; half the offsets suffice for an undirected graph
    forward = np.flatnonzero(
        (offsets[:, 0] > 0)
        | ((offsets[:, 0] == 0) & ((offsets[:, 1] > 0) | ((offsets[:, 1] == 0) & (offsets[:, 2] > 0))))
    )
    core_rank = np.cumsum(core) - 1
    nf = nbr[core_idx][:, forward]
    valid = nf >= 0
    valid[valid] = core[nf[valid]]
    src = np.repeat(np.arange(len(core_idx)), np.count_nonzero(valid, axis=1))
    dst = core_rank[nf[valid]]
    m = len(core_idx)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(m, m)).tocsr()
    _, comp = connected_components(graph, directed=True, connection="weak")
    # number clusters by their lowest core index (core_idx is increasing)
    uniq_comp, first = np.unique(comp, return_index=True)
    rank = np.empty(len(uniq_comp), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(uniq_comp))
    labels[core_idx] = rank[comp]
    # border points: the lowest cluster label among their core neighbours
    non_core = np.flatnonzero(~core)
    if len(non_core):
        nb = nbr[non_core]
        ok = nb >= 0
        ok[ok] = core[nb[ok]]
        cand = np.where(ok, labels[np.where(ok, nb, 0)], np.iinfo(np.int64).max)
        best = cand.min(1)
        has_core = best != np.iinfo(np.int64).max
        labels[non_core[has_core]] = best[has_core]
    return labels
