"""The fast localization path (issue 12): the same proposals as the reference, much sooner.

Per tag: (1) votes are one ``np.bincount`` over the concatenated cell ids of its viewpoints in
the map's ``FrustumIndex`` (``index``), straight into a dense grid over the tag's voxel box padded
by the DBSCAN radius; (2) each layer (distinct integer vote threshold; levels sharing one are
clustered once) is clustered on its own box by the exact grid DBSCAN of ``fast_clustering``;
(3) boxes from ``ndimage.find_objects`` (label order), then the reference's containment
suppression and ranking. The found order (levels in order, clusters by label) is the reference's,
so even exact ties rank the same.
``suppression="peaks"`` (``fast_peaks.peak_candidates``): the reference's peak tree, its cuts clustered a
group at a time in 4D ``dbscan_grid`` passes, only the cuts the answer depends on.
``tests/test_fast_localization.py`` checks ``pyarrow.Table.equals`` against the reference on
hand-built, randomized and 7-Scenes maps.

``covers(params)`` says which options this path serves; ``proposals.localize_all`` /
``localize_tag`` use it for those and the reference implementation for the rest.
``localize_all_fast(workers=N)`` forks N processes over the tags (the index is shared
copy-on-write; results are concatenated in tag order, so they do not depend on N).
Only numpy and scipy.ndimage are imported (no torch, open3d, scikit-learn, scipy.sparse).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tagmap.errors import TagmapError
from tagmap.localization.fast_clustering import _EPS_RTOL, _occupied_box, dbscan_grid
from tagmap.localization.index import FrustumIndex
from tagmap.localization.options import LocalizationOptions
from tagmap.localization.voting import _level_threshold, _select_rows
from tagmap.tag_map import TagMap


def covers(params: LocalizationOptions) -> bool:
    """Whether the fast path gives the reference's answers for ``params``: whole-frustum voting
    (``voting="frustum"``) scored by votes (``score="votes"``), for the object tags and, where
    there are region tags, for the region settings too. Every suppression (contain, explain,
    none, peaks), both eps rules, weighting, top-k and box margins are covered; ``score="ratio"``
    and ``voting="surface"`` run the reference implementation."""
    variants = [params]
    if params.region_tag_set():
        variants.append(params.for_region())
    return all(p.voting == "frustum" and p.score == "votes" for p in variants)


# --- votes -----------------------------------------------------------------------------------------
def gather_segments(values: np.ndarray, offsets: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate ``values[offsets[p]:offsets[p+1]]`` for ``p`` in ``pos`` (in that order), and
    each segment's length. One ``np.concatenate`` over views of the flat array (C speed)."""
    a, b = offsets[pos], offsets[pos + 1]
    lens = b - a
    if len(pos) == 1:
        return values[a[0] : b[0]], lens
    return np.concatenate([values[i:j] for i, j in zip(a.tolist(), b.tolist())]), lens


@dataclass
class VoteGrid:
    """A tag's votes on a dense grid: cell ``(a, b, c)`` is global voxel ``origin + (a, b, c)``.
    The grid has ``margin`` empty cells on every side (the DBSCAN radius)."""

    origin: np.ndarray  # (3,) int64
    counts: np.ndarray  # (X, Y, Z) int64
    weights: np.ndarray | None  # (X, Y, Z) float64, summed in the same order as the reference
    margin: int


def vote_grid(index: FrustumIndex, rows: np.ndarray, weights: np.ndarray | None, margin: int) -> VoteGrid | None:
    """Votes of the viewpoints ``rows`` (sorted map rows) as a dense grid over their voxels' box.

    One ``np.bincount`` over the concatenated cell ids: into the slab of whole (j, k) planes that
    the tag's i-range covers, then cropped (when that slab is small), else into the tag's own box
    after decoding the ids. Weighted sums add each viewpoint's weight in the order of ``rows``,
    the order the reference (``voting.count_votes``) sums them in, so the floats are the same.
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


# --- clusters and boxes -------------------------------------------------------------------------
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
    weights: np.ndarray | None,
    margin: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None:
    """DBSCAN clusters of one layer: ``occ`` (C-contiguous bool, ``r`` empty cells on every side)
    holds the layer's cells, ``origin`` the global voxel of ``occ[0, 0, 0]``; ``margin``: when
    given, the occupied cells' box is exactly ``occ`` less ``margin`` cells on every side. Returns (bmin, bmax,
    n_voxels, score-or-None) per cluster in label order, boxes as the reference makes them, or None."""
    from scipy import ndimage

    res = dbscan_grid(occ, eps_cells, min_samples)
    if res is None:  # a neighbourhood the grid labelling does not cover: the reference DBSCAN
        from tagmap.localization.clustering import grid_dbscan

        pts = np.argwhere(occ)  # C order = (i, j, k) order
        lab = grid_dbscan(pts, eps_cells, min_samples)
        labels = np.zeros(occ.shape, dtype=np.int32)
        labels[tuple(pts.T)] = lab + 1
        n = int(lab.max()) + 1 if len(lab) else 0
    else:
        labels, n = res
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
    bmin = (lo + 0.5) * s
    bmax = (hi + 0.5) * s
    flat = bmax - bmin <= 1e-12
    bmin = np.where(flat, bmin - s / 2, bmin)
    bmax = np.where(flat, bmax + s / 2, bmax)
    score = None
    if weights is not None:
        score = np.asarray(ndimage.maximum(weights, labels, index=np.arange(1, n + 1)), dtype=np.float64)
    return bmin, bmax, n_vox, score


def _level_candidates(vg: VoteGrid, params: LocalizationOptions, eps: float, margin: int) -> Any:
    """The paper's candidates (a DBSCAN per distinct level threshold), after ``params.suppression``
    (contain / explain / none, the reference's ``_suppress``): ``proposals.Candidates`` or None."""
    from tagmap.localization.proposals import _suppress_found

    s = float(params.voxel_size_m)
    weighted = bool(params.weight_by_confidence)
    counts = vg.counts
    max_votes = int(counts.max())
    thresholds = [_level_threshold(level, max_votes) for level in params.levels]
    w: Any = vg.weights
    layers: list[Any]
    if weighted:
        voted = counts >= 1
        w_max = float(w[voted].max())
        layers = [
            ((w >= level * w_max * (1 - 1e-9)) & (w > 0) & voted) if level > 0 else voted for level in params.levels
        ]
        layer_of_level = list(range(len(params.levels)))
    else:
        distinct, inv = np.unique(np.asarray(thresholds), return_inverse=True)
        layers = distinct.tolist()  # unweighted layers are vote thresholds
        layer_of_level = inv.tolist()
    proj: list[np.ndarray] = []
    if not weighted:
        proj = [counts.max(axis=(1, 2)), counts.max(axis=(0, 2)), counts.max(axis=(0, 1))]
    done: dict[int, tuple | None] = {}
    found: dict[str, list] = {k: [] for k in ("level", "votes", "bmin", "bmax", "n_voxels", "score")}
    ms = int(params.dbscan_min_samples)
    for li, level in enumerate(params.levels):
        layer = layer_of_level[li]
        if layer not in done:
            box = _box_from_projections(proj, layers[layer]) if not weighted else _occupied_box(layers[layer])
            if box is None:
                done[layer] = None
            else:
                sub = tuple(slice(b.start - margin, b.stop + margin) for b in box)  # margin cells exist
                origin = vg.origin + np.array([b.start for b in sub], dtype=np.int64)
                if weighted:
                    occ = np.ascontiguousarray(layers[layer][sub])
                    done[layer] = layer_clusters(occ, origin, eps, ms, s, w[sub], margin)
                else:
                    occ = counts[sub] >= layers[layer]
                    done[layer] = layer_clusters(occ, origin, eps, ms, s, None, margin)
        res = done[layer]
        if res is None:
            continue
        bmin, bmax, n_vox, score = res
        found["level"].append(np.full(len(n_vox), level))
        found["votes"].append(np.full(len(n_vox), thresholds[li]))
        found["bmin"].append(bmin)
        found["bmax"].append(bmax)
        found["n_voxels"].append(n_vox)
        if weighted:
            found["score"].append(score)
    return _suppress_found(found, weighted, params)


def grid_multi_level_dbscan(ijk: np.ndarray, member: np.ndarray, eps_cells: float, min_samples: int) -> np.ndarray:
    """``clustering.multi_level_dbscan``'s result (labels per layer, -1 = noise or not a member)
    through ``dbscan_grid`` on each layer's own box. ``ijk`` must be sorted in (i, j, k) order (as a
    tag's voted voxels are), so that the grid's raster order is the points' order."""
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    member = np.asarray(member, dtype=bool)
    labels = np.full(member.shape, -1, dtype=np.int64)
    r = int(math.floor(eps_cells * (1 + _EPS_RTOL)))
    for layer in range(member.shape[0]):
        idx = np.flatnonzero(member[layer])
        if len(idx) < min_samples:  # no point has min_samples neighbours: all noise, as DBSCAN says
            continue
        pts = ijk[idx]
        lo = pts.min(axis=0) - r
        local = pts - lo
        occ = np.zeros(tuple(int(x) for x in local.max(axis=0) + r + 1), dtype=bool)
        occ[local[:, 0], local[:, 1], local[:, 2]] = True
        res = dbscan_grid(occ, eps_cells, min_samples)
        if res is None:  # a neighbourhood the grid labelling does not cover
            from tagmap.localization.clustering import multi_level_dbscan

            return multi_level_dbscan(ijk, member, eps_cells, min_samples)
        grid, _ = res
        labels[layer, idx] = grid[local[:, 0], local[:, 1], local[:, 2]].astype(np.int64) - 1
    return labels


def _peak_candidates_points(vg: VoteGrid, params: LocalizationOptions) -> Any:
    """``suppression="peaks"`` where ``fast_peaks.peak_candidates`` does not apply: the reference's
    ``_peak_proposals`` on the tag's voted voxels (taken from the vote grid in (i, j, k) order, the
    reference's order), each cut clustered on the grid."""
    from tagmap.localization.proposals import _peak_proposals
    from tagmap.localization.voting import Votes

    occ = vg.counts > 0
    local = np.argwhere(occ)  # C order = (i, j, k) order
    counts = vg.counts[occ]
    w = vg.weights[occ] if vg.weights is not None else None
    none = np.zeros((0, len(counts)), dtype=bool)
    v = Votes(np.arange(len(counts)), counts, w, [], none, np.zeros(0, dtype=np.int64))
    return _peak_proposals(v, local + vg.origin, params, dbscan=grid_multi_level_dbscan)


def tag_proposals(
    rows: np.ndarray, weights: np.ndarray, index: FrustumIndex, params: LocalizationOptions
) -> dict[str, np.ndarray] | None:
    """Proposal columns of one tag (ranked, suppressed), or None: ``proposals._tag_proposals``'s result."""
    from tagmap.localization.proposals import _rank, eps_cells

    if len(rows) == 0:
        return None
    eps = eps_cells(params)
    margin = int(math.floor(eps * (1 + _EPS_RTOL)))
    vg = vote_grid(index, rows, weights if params.weight_by_confidence else None, margin)
    if vg is None:
        return None
    if params.suppression == "peaks":
        from tagmap.localization.fast_peaks import peak_candidates

        cand = peak_candidates(vg, params, eps, margin)
        if cand is NotImplemented:
            cand = _peak_candidates_points(vg, params)
    else:
        cand = _level_candidates(vg, params, eps, margin)
    return None if cand is None else _rank(cand, params)


# --- all tags, optionally in a process pool ------------------------------------------------------------
_POOL_STATE: dict[str, Any] = {}


def _pool_work(tags: list[str]) -> list[tuple[str, dict[str, np.ndarray]]]:
    st = _POOL_STATE
    out = []
    for t in tags:
        rows, weights = st["selected"][t]
        r = tag_proposals(rows, weights, st["index"], st["region_params"] if t in st["regions"] else st["params"])
        if r is not None:
            out.append((t, r))
    return out


def default_workers() -> int:
    """Cores this process may use (at most 4)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def localize_all_fast(
    tm: TagMap,
    params: LocalizationOptions,
    progress: bool = False,
    tags: Iterable[str] | None = None,
    index: FrustumIndex | None = None,
    workers: int | None = 1,
) -> Any:
    """``proposals.localize_all`` through the fast path (same table). ``workers`` > 1 runs tags in
    that many forked processes (None: ``default_workers()``; tags are few -> one process)."""
    from tagmap.localization.proposals import _to_table

    tag_list = sorted(tm.unique_tags() if tags is None else set(tags))
    for t in tag_list:
        if t not in tm:
            raise TagmapError(f"tag {t!r} is not in the map")
    selected = {t: _select_rows(tm, t, params) for t in tag_list}
    rows_all = np.concatenate([r for r, _ in selected.values()]) if selected else np.zeros(0, dtype=np.int64)
    rows_all = np.unique(rows_all)
    if index is None or not index.serves(tm.viewpoints, rows_all, params):
        index = FrustumIndex.build(tm.viewpoints, rows_all, params, progress=progress)
    if len(rows_all):
        index.check_sizes(tm.viewpoints, rows_all)
    regions = params.region_tag_set()
    region_params = params.for_region() if regions else params
    n_workers = default_workers() if workers is None else max(1, int(workers))
    if len(tag_list) < 64:
        n_workers = 1
    results: list[tuple[str, dict]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tag_list), desc="localize tags", unit="tag", file=sys.stderr)
    if n_workers > 1 and "fork" in _mp_methods():
        import multiprocessing as mp

        _POOL_STATE.update(selected=selected, index=index, params=params, regions=regions, region_params=region_params)
        chunk = max(1, min(64, len(tag_list) // (8 * n_workers)))
        chunks = [tag_list[a : a + chunk] for a in range(0, len(tag_list), chunk)]
        try:
            with mp.get_context("fork").Pool(n_workers) as pool:
                for part, names in zip(pool.imap(_pool_work, chunks), chunks):
                    results.extend(part)
                    if bar is not None:
                        bar.update(len(names))
        finally:
            _POOL_STATE.clear()
    else:
        for t in tag_list:
            rows, weights = selected[t]
            r = tag_proposals(rows, weights, index, region_params if t in regions else params)
            if r is not None:
                results.append((t, r))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return _to_table(results, params.weight_by_confidence or params.score == "ratio")


def _mp_methods() -> list[str]:
    import multiprocessing as mp

    return mp.get_all_start_methods()


def localize_tag_fast(tm: TagMap, tag: str, params: LocalizationOptions, index: FrustumIndex | None = None) -> Any:
    """One tag's proposals (the rows ``localize_all`` gives for it), reusing ``index`` when given."""
    from tagmap.localization.proposals import _to_table

    if tag not in tm:
        raise TagmapError(f"tag {tag!r} is not in the map")
    rows, weights = _select_rows(tm, tag, params)
    if len(rows) == 0:
        return _to_table([], params.weight_by_confidence or params.score == "ratio")
    if index is None or not index.serves(tm.viewpoints, rows, params):
        index = FrustumIndex.build(tm.viewpoints, rows, params)
    index.check_sizes(tm.viewpoints, np.unique(rows))
    r = tag_proposals(rows, weights, index, params.for_region() if tag in params.region_tag_set() else params)
    return _to_table([(tag, r)] if r is not None else [], params.weight_by_confidence or params.score == "ratio")
