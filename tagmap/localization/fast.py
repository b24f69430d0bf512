"""The fast localization path (issue 12): the same proposals as the reference, much sooner.

Per tag: (1) votes are one ``np.bincount`` over the concatenated cell ids of its viewpoints in
the map's ``FrustumIndex`` (``index``), straight into a dense grid over the tag's voxel box padded
by the DBSCAN radius; (2) each layer (distinct integer vote threshold; levels sharing one are
clustered once) is clustered on its own box by the exact grid DBSCAN of ``fast_clustering``;
(3) boxes from ``ndimage.find_objects`` (label order), then the reference's containment
suppression and ranking. The found order (levels in order, clusters by label) is the reference's,
so even exact ties rank the same. ``tests/test_fast_localization.py`` checks
``pyarrow.Table.equals`` against the reference on hand-built, randomized and 7-Scenes maps.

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
from tagmap.localization.fast_clustering import _EPS_RTOL, dbscan_grid
from tagmap.localization.index import FrustumIndex
from tagmap.localization.options import LocalizationOptions
from tagmap.localization.voting import _level_threshold, _select_rows
from tagmap.tag_map import TagMap


def covers(params: LocalizationOptions) -> bool:
    """Whether the fast path gives the reference's answers for ``params`` (every option today)."""
    return True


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
def _occupied_box(occ: np.ndarray) -> tuple[slice, ...] | None:
    """The bounding box of the True cells of a 3D bool array as slices (None if there are none)."""
    out = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(occ.any(axis=other))
        if len(hit) == 0:
            return None
        out.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(out)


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


def suppress_and_rank(
    level: np.ndarray,
    votes: np.ndarray,
    bmin: np.ndarray,
    bmax: np.ndarray,
    n_voxels: np.ndarray,
    score: np.ndarray | None,
) -> dict[str, np.ndarray]:
    """Containment suppression and the proposal ranking (the reference's code in ``proposals._tag_proposals``)."""
    tol = 1e-9
    contains = np.all(bmin[:, None, :] <= bmin[None, :, :] + tol, axis=2) & np.all(
        bmax[:, None, :] >= bmax[None, :, :] - tol, axis=2
    )
    higher = level[None, :] > level[:, None]
    keep = ~np.any(contains & higher, axis=1)
    level, votes, bmin, bmax, n_voxels = level[keep], votes[keep], bmin[keep], bmax[keep], n_voxels[keep]
    if score is not None:
        score = score[keep]
    sort_keys = [bmin[:, 2], bmin[:, 1], bmin[:, 0], -n_voxels]
    if score is not None:
        sort_keys.append(-score)
    sort_keys.append(-votes)
    rank = np.lexsort(tuple(sort_keys))
    out = {
        "level": level[rank],
        "votes": votes[rank],
        "bmin": bmin[rank],
        "bmax": bmax[rank],
        "n_voxels": n_voxels[rank],
    }
    if score is not None:
        out["score"] = score[rank]
    return out


def tag_proposals(rows: np.ndarray, weights: np.ndarray, index: FrustumIndex, params) -> dict[str, np.ndarray] | None:
    """Proposal columns of one tag (ranked, suppressed), or None: ``proposals._tag_proposals``'s result."""
    if len(rows) == 0:
        return None
    s = float(params.voxel_size_m)
    eps_cells = params.dbscan_eps_m / s
    margin = int(math.floor(eps_cells * (1 + _EPS_RTOL)))
    weighted = bool(params.weight_by_confidence)
    vg = vote_grid(index, rows, weights if weighted else None, margin)
    if vg is None:
        return None
    counts = vg.counts
    max_votes = int(counts.max())
    thresholds = [_level_threshold(level, max_votes) for level in params.levels]
    if weighted:
        voted = counts >= 1
        w: Any = vg.weights
        w_max = float(w[voted].max())
        layers: list[Any] = [
            ((w >= level * w_max * (1 - 1e-9)) & (w > 0) & voted) if level > 0 else voted for level in params.levels
        ]
        layer_of_level = list(range(len(params.levels)))
    else:
        distinct, inv = np.unique(np.asarray(thresholds), return_inverse=True)
        layers = distinct.tolist()  # unweighted layers are vote thresholds
        layer_of_level = inv.tolist()
        w = None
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
                    done[layer] = layer_clusters(occ, origin, eps_cells, ms, s, w[sub], margin)
                else:
                    occ = counts[sub] >= layers[layer]
                    done[layer] = layer_clusters(occ, origin, eps_cells, ms, s, None, margin)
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
    if not found["level"]:
        return None
    return suppress_and_rank(
        np.concatenate(found["level"]),
        np.concatenate(found["votes"]),
        np.concatenate(found["bmin"]),
        np.concatenate(found["bmax"]),
        np.concatenate(found["n_voxels"]),
        np.concatenate(found["score"]) if weighted else None,
    )


# --- all tags, optionally in a process pool ------------------------------------------------------------
_POOL_STATE: dict[str, Any] = {}


def _pool_work(tags: list[str]) -> list[tuple[str, dict[str, np.ndarray]]]:
    st = _POOL_STATE
    out = []
    for t in tags:
        rows, weights = st["selected"][t]
        r = tag_proposals(rows, weights, st["index"], st["params"])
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

        _POOL_STATE.update(selected=selected, index=index, params=params)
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
            r = tag_proposals(rows, weights, index, params)
            if r is not None:
                results.append((t, r))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return _to_table(results, params.weight_by_confidence)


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
        return _to_table([], params.weight_by_confidence)
    if index is None or not index.serves(tm.viewpoints, rows, params):
        index = FrustumIndex.build(tm.viewpoints, rows, params)
    index.check_sizes(tm.viewpoints, np.unique(rows))
    r = tag_proposals(rows, weights, index, params)
    return _to_table([(tag, r)] if r is not None else [], params.weight_by_confidence)
