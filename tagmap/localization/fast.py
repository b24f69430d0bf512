"""The grid engine (issue 12): a tag's candidates from bincount votes on a dense grid.

``GridEngine`` implements ``engine.Engine``. Its state is the map's ``index.FrustumIndex`` (every
viewpoint's frustum voxels, surface-aware voting's masks applied, as one CSR array). Per tag:
(1) votes are one ``np.bincount`` over the concatenated cell ids of its viewpoints, straight into
a dense grid over the tag's voxel box padded by the DBSCAN radius (``vote_grid``); weighted votes
and the ratio score make a float *value* grid beside the counts (``scored``); (2) under a level
suppression each layer (distinct integer vote threshold; levels sharing one are clustered once,
or a value cut) is clustered on its own box by the exact grid DBSCAN of ``fast_clustering``, boxes
from ``ndimage.find_objects`` in label order (``level_candidates``: the found order is the
reference's, so even exact ties rank the same); (3) under ``suppression="peaks"`` the peak tree of
``fast_peaks``. ``tests/test_fast_localization.py`` checks the tables against the reference
(``tests/localization_reference.py``) on hand-built, randomized and 7-Scenes maps, for every option.
Only numpy and scipy.ndimage are imported (no torch, open3d, scikit-learn, scipy.sparse).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from tagmap.localization.engine import Candidates, TagRecipe, cell_boxes, level_threshold, ratio_lift, value_cut
from tagmap.localization.fast_clustering import dbscan_grid, occupied_box
from tagmap.localization.fast_peaks import peak_candidates
from tagmap.localization.grid import ball_radius
from tagmap.localization.index import FrustumIndex, gather_segments
from tagmap.localization.options import VotingOptions
from tagmap.viewpoints import ViewpointTable


class GridEngine:
    """The library's localization engine (``engine.Engine``; the module docstring)."""

    name = "grid"

    def prepare(
        self, viewpoints: ViewpointTable, rows: np.ndarray, voting: VotingOptions, progress: bool = False
    ) -> FrustumIndex:
        return FrustumIndex.build(viewpoints, rows, voting, progress=progress)

    def serves(self, state: Any, viewpoints: ViewpointTable, rows: np.ndarray, voting: VotingOptions) -> bool:
        return isinstance(state, FrustumIndex) and state.serves(viewpoints, rows, voting)

    def check(self, state: FrustumIndex, viewpoints: ViewpointTable, rows: np.ndarray) -> None:
        if len(rows):
            state.check_sizes(viewpoints, np.unique(rows))

    def candidates(
        self, state: FrustumIndex, rows: np.ndarray, weights: np.ndarray, recipe: TagRecipe, views: np.ndarray | None
    ) -> Candidates | None:
        margin = ball_radius(recipe.eps_cells)
        vg = vote_grid(state, rows, weights if recipe.weighted else None, margin)
        if vg is None:
            return None
        if recipe.ratio is not None:
            assert views is not None, "score='ratio' needs the rows of every kept viewpoint"
            vg = with_ratio(vg, state, len(rows), views, recipe)
        if recipe.peaks is not None:
            return peak_candidates(vg, recipe.peaks, recipe.eps_cells, recipe.min_samples, state.voxel_size_m)
        return level_candidates(vg, recipe.levels, recipe.eps_cells, recipe.min_samples, state.voxel_size_m)


# --- votes -----------------------------------------------------------------------------------------
@dataclass
class VoteGrid:
    """A tag's votes on a dense grid: cell ``(a, b, c)`` is global voxel ``origin + (a, b, c)``.
    The grid has ``margin`` empty cells on every side (the DBSCAN radius). ``value`` is what the
    levels cut when it is not the count: weighted votes (summed in the rows' order, as the
    reference sums them) and/or the ratio lift; None: the counts."""

    origin: np.ndarray  # (3,) int64
    counts: np.ndarray  # (X, Y, Z) int64
    value: np.ndarray | None  # (X, Y, Z) float64
    margin: int


def vote_grid(index: FrustumIndex, rows: np.ndarray, weights: np.ndarray | None, margin: int) -> VoteGrid | None:
    """Votes of the viewpoints ``rows`` (sorted map rows) as a dense grid over their voxels' box.

    One ``np.bincount`` over the concatenated cell ids: into the slab of whole (j, k) planes that
    the tag's i-range covers, then cropped (when that slab is small), else into the tag's own box
    after decoding the ids. Weighted sums add each viewpoint's weight in the order of ``rows``.
    """
    pos = index.positions(rows)
    ids, lens = gather_segments(index.lin, index.offsets, pos)
    if len(ids) == 0:
        return None
    nonempty = lens > 0
    tlo = index.vlo[pos[nonempty]].min(axis=0)
    thi = index.vhi[pos[nonempty]].max(axis=0)
    dims = thi - tlo + 1
    S1, S2 = int(index.shape[1]), int(index.shape[2])
    g0 = tlo - index.grid_lo
    out_shape = tuple(int(d + 2 * margin) for d in dims)
    w_rep = np.repeat(weights, lens) if weights is not None else None
    slab_cells = int(dims[0]) * S1 * S2
    local_cells = int(np.prod(dims))
    counts = np.zeros(out_shape, dtype=np.int64)
    wgrid = np.zeros(out_shape, dtype=np.float64) if weights is not None else None
    inner = tuple(slice(margin, margin + int(d)) for d in dims)
    if slab_cells <= max(4 * local_cells, len(ids)):
        base = int(g0[0]) * S1 * S2
        rel = ids - base if base else ids
        sl = (slice(None), slice(int(g0[1]), int(g0[1] + dims[1])), slice(int(g0[2]), int(g0[2] + dims[2])))
        c = np.bincount(rel, minlength=slab_cells).reshape(int(dims[0]), S1, S2)
        counts[inner] = c[sl]
        if wgrid is not None:
            wgrid[inner] = np.bincount(rel, weights=w_rep, minlength=slab_cells).reshape(int(dims[0]), S1, S2)[sl]
    else:
        ids64 = ids.astype(np.int64)
        k = ids64 % S2 - g0[2]
        ij = ids64 // S2
        j = ij % S1 - g0[1]
        i = ij // S1 - g0[0]
        rel = (i * dims[1] + j) * dims[2] + k
        counts[inner] = np.bincount(rel, minlength=local_cells).reshape(tuple(int(d) for d in dims))
        if wgrid is not None:
            wgrid[inner] = np.bincount(rel, weights=w_rep, minlength=local_cells).reshape(tuple(int(d) for d in dims))
    return VoteGrid(tlo - margin, counts, wgrid, margin)


def with_ratio(vg: VoteGrid, index: FrustumIndex, n_tagged: int, views: np.ndarray, recipe: TagRecipe) -> VoteGrid:
    """The vote grid with ``score="ratio"``'s lift as its value (``engine.ratio_lift``; the seen
    counts from every kept viewpoint ``views`` of the index), over the voted cells in raster order."""
    assert recipe.ratio is not None
    voted = vg.counts > 0
    counts = vg.counts[voted]
    votes = vg.value[voted] if vg.value is not None else counts
    seen = index.seen_counts(views, np.argwhere(voted) + vg.origin)
    lift = np.zeros(vg.counts.shape, dtype=np.float64)
    lift[voted] = ratio_lift(votes, counts, seen, n_tagged, len(views), recipe.ratio)
    return replace(vg, value=lift)


# --- clusters and boxes (the level suppressions) -------------------------------------------------------
def _box_from_projections(proj: Sequence[np.ndarray], threshold) -> tuple[slice, ...] | None:
    """The box of the cells whose value reaches ``threshold``, from per-axis maxima (a slab has such a
    cell iff its maximum reaches it)."""
    out = []
    for p in proj:
        hit = np.flatnonzero(p >= threshold)
        if len(hit) == 0:
            return None
        out.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(out)


def layer_clusters(
    occ: np.ndarray,
    origin: np.ndarray,
    eps_cells: float,
    min_samples: int,
    s: float,
    value: np.ndarray | None,
    margin: int | None = None,
) -> Candidates | None:
    """DBSCAN clusters of one layer: ``occ`` (C-contiguous bool, ``r`` empty cells on every side)
    holds the layer's cells, ``origin`` the global voxel of ``occ[0, 0, 0]``; ``margin``: when
    given, the occupied cells' box is exactly ``occ`` less ``margin`` cells on every side. Returns the
    clusters' boxes, voxel counts and (with ``value``) largest values in label order, levels and
    votes left 0 for the caller, or None."""
    from scipy import ndimage

    labels, n = dbscan_grid(occ, eps_cells, min_samples)
    if n == 0:
        return None
    if n == 1:
        # one cluster: n_voxels is the labelled count; when that is every occupied cell (no noise),
        # the box is the occupied box, which the caller's margin fixes: (r, ..., shape - r)
        n_vox = np.array([np.count_nonzero(labels)], dtype=np.int64)
        if n_vox[0] == np.count_nonzero(occ) and margin is not None:
            lo = origin[None, :] + margin
            hi = origin[None, :] + np.array(occ.shape, dtype=np.int64)[None, :] - 1 - margin
        else:
            o = ndimage.find_objects(labels, max_label=1)[0]
            lo = np.array([[sl.start for sl in o]], dtype=np.int64) + origin
            hi = np.array([[sl.stop - 1 for sl in o]], dtype=np.int64) + origin
    else:
        objs = ndimage.find_objects(labels, max_label=n)
        lo = np.array([[sl.start for sl in o] for o in objs], dtype=np.int64) + origin
        hi = np.array([[sl.stop - 1 for sl in o] for o in objs], dtype=np.int64) + origin
        n_vox = np.bincount(labels.reshape(-1), minlength=n + 1)[1:]
    bmin, bmax = cell_boxes(lo, hi, s)
    score = None
    if value is not None:
        score = np.asarray(ndimage.maximum(value, labels, index=np.arange(1, n + 1)), dtype=np.float64)
    zeros = np.zeros(len(n_vox))
    return Candidates(zeros, zeros.astype(np.int64), bmin, bmax, n_vox, score)


def level_candidates(
    vg: VoteGrid, levels: tuple[float, ...], eps: float, min_samples: int, s: float
) -> Candidates | None:
    """The paper's candidates: a DBSCAN per distinct level threshold (or value cut), in level order,
    before suppression."""
    margin = vg.margin
    scored = vg.value is not None
    counts = vg.counts
    max_votes = int(counts.max())
    thresholds = [level_threshold(level, max_votes) for level in levels]
    w: Any = vg.value
    layers: list[Any]
    if scored:
        voted = counts >= 1
        w_max = float(w[voted].max())
        layers = [(value_cut(w, level * w_max) & voted) if level > 0 else voted for level in levels]
        layer_of_level = list(range(len(levels)))
    else:
        distinct, inv = np.unique(np.asarray(thresholds), return_inverse=True)
        layers = distinct.tolist()  # unweighted layers are vote thresholds
        layer_of_level = inv.tolist()
    proj: list[np.ndarray] = []
    if not scored:
        proj = [counts.max(axis=(1, 2)), counts.max(axis=(0, 2)), counts.max(axis=(0, 1))]
    done: dict[int, Candidates | None] = {}
    found: list[Candidates] = []
    for li, level in enumerate(levels):
        layer = layer_of_level[li]
        if layer not in done:
            box = _box_from_projections(proj, layers[layer]) if not scored else occupied_box(layers[layer])
            if box is None:
                done[layer] = None
            else:
                sub = tuple(slice(b.start - margin, b.stop + margin) for b in box)  # margin cells exist
                origin = vg.origin + np.array([b.start for b in sub], dtype=np.int64)
                if scored:
                    occ = np.ascontiguousarray(layers[layer][sub])
                    done[layer] = layer_clusters(occ, origin, eps, min_samples, s, w[sub], margin)
                else:
                    occ = counts[sub] >= layers[layer]
                    done[layer] = layer_clusters(occ, origin, eps, min_samples, s, None, margin)
        res = done[layer]
        if res is None:
            continue
        n = len(res.n_voxels)
        found.append(res._replace(level=np.full(n, level), votes=np.full(n, thresholds[li])))
    return Candidates.concat(found, scored)
