"""Peaks on the vote grid (``suppression="peaks"``, the grid engine): the reference's peak tree
(``tests/localization_reference.py``: every cut clustered, a tree of clusters), the same answers,
from a few 4D ``dbscan_grid`` passes over only the cuts the answer depends on (``peak_candidates``;
docs/localization.md, "Peaks"). ``tests/test_fast_localization.py`` compares it array for array
with the reference's tree.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tagmap.localization.engine import Candidates, cell_boxes, peak_cuts, value_cut
from tagmap.localization.fast_clustering import dbscan_grid, occupied_box
from tagmap.localization.options import PeakOptions

# a group of cuts shares one box while their own boxes are over 1/_GROUP_RATIO of its size
_GROUP_RATIO = 4
# parents by one bincount over (node, node) pairs up to this many bins, else by sorting the pairs
_PARENT_BINCOUNT_MAX = 1 << 22


class _CutBatch:
    """Labels of the cuts ``start .. stop-1`` (ascending), clustered in one 4D ``dbscan_grid`` pass on
    the box of cut ``start`` (which holds every higher cut's cells: cuts are nested) plus the margin."""

    def __init__(self, start: int, stop: int, labels: np.ndarray, lo: np.ndarray, slab_start: np.ndarray):
        self.start, self.stop = start, stop
        self.labels = labels  # (stop - start, X, Y, Z) int32, slab-major numbering, 0 = none
        self.lo = lo  # (3,) the box's first cell in vote-grid coordinates
        self.slab_start = slab_start  # labels of slab j are slab_start[j] + 1 .. slab_start[j + 1]
        self.n = int(slab_start[-1])


def peak_candidates(
    vg: Any, peaks: PeakOptions, eps: float, min_samples: int, voxel_size_m: float
) -> Candidates | None:
    """``suppression="peaks"``: exactly the reference's peak tree (same nodes, parents by the same
    majority rule, same tie-breaking), computed on the vote grid ``vg`` (``fast.VoteGrid``: counts,
    value, origin, margin), and only on the cuts the answer depends on.

    The cuts are clustered from the top down, many in one 4D ``dbscan_grid`` pass. Below the
    lowest cut whose threshold reaches ``peak_min_level`` no leaf can be kept, so the tree is built
    on the cuts from there up (``c_stop``); lower cuts matter only (a) for a leaf whose climb
    reaches ``c_stop`` without meeting a better peak, when ``height - thr[c_stop - 1]`` misses the
    prominence floor (a merge further down could still fail it: with the merge at a lower cut or 0,
    ``height - merge`` only grows, so when it passes at ``c_stop - 1`` it passes below too), and (b)
    for a box climb that reaches ``c_stop`` when the parent below still reaches ``peak_extent`` of
    the height. Then the next lower cuts are clustered (one more pass) and the tree rebuilt, until
    neither holds or every cut is in. Returns ``engine.Candidates`` or None."""
    s = float(voxel_size_m)
    margin = vg.margin
    counts = vg.counts
    weighted = vg.value is not None
    voted = counts > 0
    w_grid: Any = vg.value
    value_voted = np.asarray(w_grid[voted] if weighted else counts[voted], dtype=np.float64)
    vmax = float(value_voted.max())
    if weighted and not math.isfinite(vmax):
        raise ValueError("peak_candidates: the vote values are not finite")
    if weighted and not vmax > 0:
        return _flat_value_peaks(vg, eps, min_samples, s)
    max_votes = int(counts.max())
    thr = peak_cuts(max_votes, vmax, weighted, int(peaks.peak_levels))
    if not weighted:
        proj = [counts.max(axis=(1, 2)), counts.max(axis=(0, 2)), counts.max(axis=(0, 1))]
    n_thr = len(thr)
    value_grid = w_grid if weighted else counts
    ms = int(min_samples)

    def member(c: int, sub: tuple[slice, ...]) -> np.ndarray:
        if c == 0:
            return counts[sub] >= 1
        return value_cut(w_grid[sub], thr[c])

    def one_batch(start: int, stop: int, box: tuple[slice, ...] | None) -> _CutBatch:
        n = stop - start
        if box is None:
            return _CutBatch(
                start, stop, np.zeros((n, 1, 1, 1), np.int32), np.zeros(3, np.int64), np.zeros(n + 1, np.int64)
            )
        sub = tuple(slice(b.start - margin, b.stop + margin) for b in box)
        if weighted:
            occ = np.stack([member(c, sub) for c in range(start, stop)])
        else:
            occ = counts[sub][None] >= thr[start:stop, None, None, None]
        lab, _ = dbscan_grid(occ, eps, ms)
        slab_max = np.maximum.accumulate(lab.reshape(n, -1).max(axis=1).astype(np.int64))
        return _CutBatch(start, stop, lab, np.array([b.start for b in sub], np.int64), np.concatenate([[0], slab_max]))

    def batch(start: int, stop: int) -> list[_CutBatch]:
        """The cuts start .. stop-1 clustered, in groups whose boxes are within 2x of the group's
        lowest cut's box (cells cost the labelling; nested cuts shrink): the groups top-down."""
        if weighted:
            return [one_batch(start, stop, occupied_box(member(start, (slice(None),) * 3)))]
        t = thr[start:stop]
        lo_hi = []
        for pr in proj:  # per axis, the first and last slab reaching each threshold
            first = np.searchsorted(np.maximum.accumulate(pr), t)
            last = len(pr) - np.searchsorted(np.maximum.accumulate(pr[::-1]), t)
            lo_hi.append((first, last))
        sizes = np.prod([np.maximum(b - a, 0) + 2 * margin for a, b in lo_hi], axis=0).tolist()
        groups = []
        i = 0
        while i < len(t):
            j = i + 1
            while j < len(t) and sizes[j] * _GROUP_RATIO > sizes[i]:
                j += 1
            empty = lo_hi[0][0][i] >= lo_hi[0][1][i]  # nothing reaches the threshold
            box = None if empty else tuple(slice(int(a[i]), int(b[i])) for a, b in lo_hi)
            groups.append(one_batch(start + i, start + j, box))
            i = j
        return groups[::-1]

    def pairs(up: np.ndarray, dn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(label above, label below) of every labelled cell above that is labelled below."""
        m = (up > 0) & (dn > 0)
        return up[m], dn[m]

    def cells(b: _CutBatch, j: int, lab: int) -> np.ndarray:
        """Vote-grid cells (N, 3) of label ``lab`` in slab ``j`` of batch ``b``."""
        return np.argwhere(b.labels[j] == lab) + b.lo

    # thr is increasing, so "thr[c] >= floor" holds on an upper range of cuts
    hits = np.flatnonzero(thr >= peaks.peak_min_level * vmax)
    c_stop0 = int(hits[0]) if len(hits) else n_thr - 1
    batches: list[_CutBatch] = batch(c_stop0, n_thr)
    c_stop = c_stop0
    while True:
        bs = batches[::-1]  # cut-ascending
        base = np.cumsum([0] + [b.n for b in bs])
        n_nodes = int(base[-1])
        node_cut = np.empty(n_nodes, dtype=np.int64)
        for b, b0 in zip(bs, base[:-1]):
            node_cut[b0 : b0 + b.n] = b.start + np.repeat(np.arange(b.stop - b.start), np.diff(b.slab_start))
        if n_nodes == 0:
            if c_stop == 0:
                return None
            batches.extend(batch(0, c_stop))
            c_stop = 0
            continue
        # parents: the cluster one cut lower holding most of the node's cells (ties: the lowest label)
        a_parts, b_parts = [], []
        for i, (b, b0) in enumerate(zip(bs, base[:-1])):
            if b.stop - b.start > 1 and b.n:
                up, dn = pairs(b.labels[1:], b.labels[:-1])
                a_parts.append(up.astype(np.int64) + (b0 - 1))
                b_parts.append(dn.astype(np.int64) + (b0 - 1))
            if i > 0:  # the lowest slab of this batch over the top slab of the batch below
                lower, l0 = bs[i - 1], base[i - 1]
                sh = b.labels.shape[1:]
                o = b.lo - lower.lo
                if lower.n and b.n:
                    dn_sl = lower.labels[-1][o[0] : o[0] + sh[0], o[1] : o[1] + sh[1], o[2] : o[2] + sh[2]]
                    up, dn = pairs(b.labels[0], dn_sl)
                    a_parts.append(up.astype(np.int64) + (b0 - 1))
                    b_parts.append(dn.astype(np.int64) + (l0 - 1))
        parent = np.full(n_nodes, -1, dtype=np.int64)
        if a_parts:
            pa, pb = np.concatenate(a_parts), np.concatenate(b_parts)
            if len(pa):
                if n_nodes * n_nodes <= _PARENT_BINCOUNT_MAX:
                    mat = np.bincount(pa * n_nodes + pb, minlength=n_nodes * n_nodes).reshape(n_nodes, n_nodes)
                    has = mat.max(axis=1) > 0
                    parent[has] = mat.argmax(axis=1)[has]
                else:
                    key, cnt = np.unique(pa * n_nodes + pb, return_counts=True)
                    ka, kb = key // n_nodes, key % n_nodes
                    order = np.lexsort((kb, -cnt, ka))
                    first = np.ones(len(order), dtype=bool)
                    first[1:] = ka[order][1:] != ka[order][:-1]
                    parent[ka[order][first]] = kb[order][first]
        # the peak value of every node (the tree compares those of leaves)
        peak_value = np.full(n_nodes, -np.inf)
        for b, b0 in zip(bs, base[:-1]):
            if b.n:
                flat = b.labels.reshape(len(b.labels), -1)
                sl = b.labels.shape[1:]
                vbox = value_grid[b.lo[0] : b.lo[0] + sl[0], b.lo[1] : b.lo[1] + sl[1], b.lo[2] : b.lo[2] + sl[2]]
                vflat = np.broadcast_to(vbox.reshape(1, -1), flat.shape)
                m = flat > 0
                np.maximum.at(peak_value, flat[m].astype(np.int64) + (b0 - 1), vflat[m].astype(np.float64))
        nc = node_cut.tolist()
        par = parent.tolist()
        pv = peak_value.tolist()
        children: list[list[int]] = [[] for _ in range(n_nodes)]
        for k in range(n_nodes):
            if par[k] >= 0:
                children[par[k]].append(k)
        top_down = sorted(range(n_nodes), key=lambda k: -nc[k])
        best = list(range(n_nodes))
        for k in top_down:
            for c in children[k]:
                bb, cur = best[c], best[k]
                if cur == k or (nc[bb], pv[bb]) > (nc[cur], pv[cur]):
                    best[k] = bb
        thr_l = thr.tolist()
        need = c_stop  # the lowest cut the answer needs
        below = thr_l[c_stop - 1] if c_stop > 0 else None
        kept = []
        for p in (k for k in range(n_nodes) if not children[k]):
            height = thr_l[nc[p]]
            a, merge, last = par[p], 0.0, p
            found = False
            while a >= 0:
                if best[a] != p:
                    merge = thr_l[nc[a]]
                    found = True
                    break
                last, a = a, par[a]
            if not height >= peaks.peak_min_level * vmax:
                continue
            # climbed to c_stop without a better peak: the merge is lower down (or none), and it
            # passes wherever it passes one cut below (height - merge only grows as merge falls)
            if (
                not found
                and below is not None
                and nc[last] == c_stop
                and not height - below >= peaks.peak_min_prominence * vmax
            ):
                ok = np.flatnonzero(height - thr[:c_stop] >= peaks.peak_min_prominence * vmax)
                need = min(need, int(ok[-1]) + 1 if len(ok) else 0)
                continue
            if height - merge >= peaks.peak_min_prominence * vmax:
                kept.append(p)
        if not kept:
            kept = [best[int(np.argmax(node_cut))]]
        kept_set = set(kept)
        n_kept_below = [0] * n_nodes
        for k in top_down:
            n_kept_below[k] += int(k in kept_set)
            if par[k] >= 0:
                n_kept_below[par[k]] += n_kept_below[k]
        boxes = []
        for p in kept:
            height = thr_l[nc[p]]
            box_node, a = p, par[p]
            while a >= 0 and n_kept_below[a] == 1 and thr_l[nc[a]] >= peaks.peak_extent * height:
                box_node, a = a, par[a]
            if a < 0 and below is not None and nc[box_node] == c_stop and below >= peaks.peak_extent * height:
                ok = np.flatnonzero(~(thr[:c_stop] >= peaks.peak_extent * height))
                need = min(need, int(ok[-1]) + 1 if len(ok) else 0)
            boxes.append(box_node)
        if need < c_stop:
            batches.extend(batch(need, c_stop))
            c_stop = need
            continue
        break

    def locate(k: int) -> tuple[_CutBatch, int, int]:
        i = int(np.searchsorted(base, k, side="right")) - 1
        b = bs[i]
        lab = k - int(base[i]) + 1
        return b, int(np.searchsorted(b.slab_start, lab, side="left")) - 1, lab

    out = []
    for p, box_node in zip(kept, boxes):
        height = thr_l[nc[p]]
        b, j, lab = locate(box_node)
        ijk = cells(b, j, lab) + vg.origin
        lo, hi = cell_boxes(ijk.min(axis=0)[None], ijk.max(axis=0)[None], s)
        bp, jp, labp = locate(p)
        pc = cells(bp, jp, labp)
        votes = int(counts[pc[:, 0], pc[:, 1], pc[:, 2]].max())
        out.append((height / vmax, votes, lo[0], hi[0], len(ijk), float(peak_value[p])))
    return Candidates.of_peaks(out, weighted)


def _flat_value_peaks(vg: Any, eps: float, min_samples: int, s: float) -> Candidates | None:
    """The peak tree where no voted voxel has a positive value (every weight 0): every cut above
    the first is empty, so each cluster of the voted voxels is a leaf of height 0 that is kept with
    its own box (level 0 / 0 = NaN, as the reference's tree gives)."""
    labels, n = dbscan_grid(vg.counts > 0, eps, min_samples)
    if n == 0:
        return None
    out = []
    for lab in range(1, n + 1):
        ijk = np.argwhere(labels == lab)
        lo, hi = cell_boxes(ijk.min(axis=0)[None] + vg.origin, ijk.max(axis=0)[None] + vg.origin, s)
        votes = int(vg.counts[ijk[:, 0], ijk[:, 1], ijk[:, 2]].max())
        value = float(vg.value[ijk[:, 0], ijk[:, 1], ijk[:, 2]].max())
        with np.errstate(invalid="ignore"):
            level = np.float64(0.0) / 0.0  # height / maximum, as the tree divides (the same NaN)
        out.append((level, votes, lo[0], hi[0], len(ijk), value))
    return Candidates.of_peaks(out, True)
