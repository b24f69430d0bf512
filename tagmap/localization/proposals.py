"""Proposals: clusters of voted voxels become boxes, suppressed, ranked and given ids.

The paper (``suppression="contain"``): for each normalized vote level the selected voxels are
clustered with DBSCAN; each cluster gives an axis-aligned box (the extent of its voxel centres,
padded by half a voxel only on axes of zero extent). A proposal whose box contains the box of a
proposal of a higher level is removed (equal boxes count as containing; the higher level
survives). ``"explain"`` removes it only when the contained higher boxes hold at least
``explain_ratio`` of its voxels; ``"none"`` keeps every cluster.

``suppression="peaks"`` (issue 13, split at vote valleys) builds one proposal per vote peak
instead: the vote field is cut at up to ``peak_levels`` thresholds, each cut clustered, the
clusters form a tree (a cluster's parent is the cluster one cut lower that holds its voxels);
leaves are peaks, a peak's prominence is its height above the cut where it merges with a higher
peak. Peaks at least ``peak_min_level`` high and ``peak_min_prominence`` prominent (shares of the
maximum) are kept; each is boxed by its largest cluster on the way down that holds no other kept
peak and reaches ``peak_extent`` of the peak's height.

Region tags (``region_tags``) are localized with the region settings (``for_region``).
``box_margin_m`` grows every box. Proposal ids are ``f"{tag}#{k}"``, ``k`` ranked by votes desc,
(score desc when the table has scores,) n_voxels desc, then (xmin, ymin, zmin).
``localize_tag`` equals the tag's rows of ``localize_all``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from tagmap import artifacts
from tagmap.errors import TagmapError
from tagmap.localization.clustering import multi_level_dbscan
from tagmap.localization.frusta import FrustumVoxels, voting_key
from tagmap.localization.grid import voxel_centers
from tagmap.localization.options import LocalizationOptions
from tagmap.localization.voting import Votes, _select_rows, count_votes
from tagmap.tag_map import TagMap

_COLUMNS = ("tag", "proposal_id", "votes", "level", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "n_voxels")
# "<" on the integer grid: voxel-centre distances are square roots of integers, so "< eps" is
# "<= eps" with eps just below itself (clustering.neighbour_offsets has a 1e-9 tolerance)
_STRICT = 1 - 1e-6

Candidates = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]


def eps_cells(params: LocalizationOptions) -> float:
    """The DBSCAN radius in voxels, for the options' neighbourhood rule at exactly eps."""
    eps = params.dbscan_eps_m / params.voxel_size_m
    return eps * _STRICT if params.dbscan_eps_rule == "<" else eps


def _box(centres: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = centres.min(0), centres.max(0)
    flat = hi - lo <= 1e-12
    return np.where(flat, lo - s / 2, lo), np.where(flat, hi + s / 2, hi)


def _level_proposals(v: Votes, ijk_all: np.ndarray, params: LocalizationOptions) -> Candidates | None:
    """The paper's proposals: a DBSCAN per level, then containment suppression (or a variant)."""
    s = params.voxel_size_m
    w = v.weights
    found: dict[str, list] = {k: [] for k in ("level", "votes", "bmin", "bmax", "n_voxels", "score")}
    labels_all = multi_level_dbscan(ijk_all, v.member, eps_cells(params), int(params.dbscan_min_samples))
    for li, level in enumerate(params.levels):
        labels = labels_all[v.layer_of_level[li]]
        in_cluster = labels >= 0
        if not in_cluster.any():
            continue
        lab = labels[in_cluster]
        order = np.argsort(lab, kind="stable")
        lab = lab[order]
        centres = voxel_centers(ijk_all[in_cluster][order], s)
        change = np.empty(len(lab), dtype=bool)
        change[0] = True
        np.not_equal(lab[1:], lab[:-1], out=change[1:])
        starts = np.flatnonzero(change)
        bmin = np.minimum.reduceat(centres, starts, axis=0)
        bmax = np.maximum.reduceat(centres, starts, axis=0)
        flat = bmax - bmin <= 1e-12
        bmin = np.where(flat, bmin - s / 2, bmin)
        bmax = np.where(flat, bmax + s / 2, bmax)
        n_vox = np.diff(np.append(starts, len(lab)))
        found["level"].append(np.full(len(starts), level))
        found["votes"].append(np.full(len(starts), v.thresholds[li]))
        found["bmin"].append(bmin)
        found["bmax"].append(bmax)
        found["n_voxels"].append(n_vox)
        if w is not None:
            found["score"].append(np.maximum.reduceat(w[in_cluster][order], starts))
    return _suppress_found(found, w is not None, params)


def _suppress_found(found: dict[str, list], weighted: bool, params: LocalizationOptions) -> Candidates | None:
    """The candidates of every level (lists of per-level arrays, as ``_level_proposals`` and the
    fast path collect them), concatenated and suppressed; None when there are none."""
    if not found["level"]:
        return None
    levels = np.concatenate(found["level"])
    votes = np.concatenate(found["votes"])
    bmin = np.concatenate(found["bmin"])
    bmax = np.concatenate(found["bmax"])
    n_voxels = np.concatenate(found["n_voxels"])
    score = np.concatenate(found["score"]) if weighted else None
    keep = _suppress(levels, bmin, bmax, n_voxels, params)
    return levels[keep], votes[keep], bmin[keep], bmax[keep], n_voxels[keep], None if score is None else score[keep]


def _suppress(
    levels: np.ndarray, bmin: np.ndarray, bmax: np.ndarray, n_voxels: np.ndarray, params: LocalizationOptions
) -> np.ndarray:
    """Which level proposals survive ``params.suppression`` (contain / explain / none)."""
    if params.suppression == "none":
        return np.ones(len(levels), dtype=bool)
    tol = 1e-9
    contains = np.all(bmin[:, None, :] <= bmin[None, :, :] + tol, axis=2) & np.all(
        bmax[:, None, :] >= bmax[None, :, :] - tol, axis=2
    )
    higher = levels[None, :] > levels[:, None]
    if params.suppression == "contain":
        # p dies when it contains the box of any proposal of a higher level
        return ~np.any(contains & higher, axis=1)
    # explain: p dies only when the higher-level boxes it contains hold explain_ratio of its
    # voxels (the outermost contained boxes are summed, one of each set of equal boxes); a box
    # equal to a higher level's dies (the higher one survives), as under containment
    inner = contains & higher
    strict = contains & ~contains.T
    explained = np.zeros(len(levels))
    for i in np.flatnonzero(inner.any(axis=1)):
        js = np.flatnonzero(inner[i])
        if (contains[i, js] & contains[js, i]).any():
            explained[i] = np.inf
            continue
        top = js[~np.any(strict[np.ix_(js, js)], axis=0)]
        _, first = np.unique(np.round(np.concatenate([bmin[top], bmax[top]], axis=1), 9), axis=0, return_index=True)
        explained[i] = n_voxels[top[first]].sum() / n_voxels[i]
    return explained < params.explain_ratio


def _peak_proposals(
    v: Votes, ijk_all: np.ndarray, params: LocalizationOptions, dbscan: Callable[..., np.ndarray] = multi_level_dbscan
) -> Candidates | None:
    """One proposal per vote peak (``suppression="peaks"``; the module docstring). ``dbscan``: a
    function with ``multi_level_dbscan``'s signature and results (the fast path passes its own)."""
    s = params.voxel_size_m
    counts = v.counts
    weighted = v.weights is not None
    value = np.asarray(v.weights if weighted else counts, dtype=np.float64)
    vmax = float(value.max())
    max_votes = int(counts.max())
    n_cuts = int(params.peak_levels)
    if not weighted:
        # every integer vote count, or n_cuts of them spread from 1 to the maximum
        thr = np.arange(1, max_votes + 1, dtype=np.float64)
        if len(thr) > n_cuts:
            thr = np.unique(np.ceil(np.linspace(1, max_votes, n_cuts)))
        member = value[None, :] >= thr[:, None]
    else:
        thr = vmax * np.arange(n_cuts) / n_cuts
        member = np.stack([counts >= 1] + [(value >= t * (1 - 1e-9)) & (value > 0) for t in thr[1:]])
    labels = dbscan(ijk_all, member, eps_cells(params), int(params.dbscan_min_samples))
    # the nodes of the cluster tree: (cut, voxel indices), and per cut label -> node
    node_cut: list[int] = []
    node_vox: list[np.ndarray] = []
    node_of: list[dict[int, int]] = []
    for li in range(len(thr)):
        lab = labels[li]
        ids: dict[int, int] = {}
        idx = np.flatnonzero(lab >= 0)
        if len(idx):
            idx = idx[np.argsort(lab[idx], kind="stable")]
            for part in np.split(idx, np.flatnonzero(np.diff(lab[idx])) + 1):
                ids[int(lab[part[0]])] = len(node_cut)
                node_cut.append(li)
                node_vox.append(part)
        node_of.append(ids)
    n_nodes = len(node_cut)
    if n_nodes == 0:
        return None
    parent = np.full(n_nodes, -1, dtype=np.int64)
    children: list[list[int]] = [[] for _ in range(n_nodes)]
    for k in range(n_nodes):
        li = node_cut[k]
        if li == 0:
            continue
        below = labels[li - 1][node_vox[k]]
        below = below[below >= 0]
        if len(below):
            parent[k] = node_of[li - 1][int(np.bincount(below).argmax())]
            children[int(parent[k])].append(k)
    top_down = sorted(range(n_nodes), key=lambda k: -node_cut[k])
    # the best leaf below every node: highest cut, then highest value
    peak_value = np.array([value[vox].max() for vox in node_vox])
    best = np.arange(n_nodes)
    for k in top_down:
        for c in children[k]:
            b, cur = best[c], best[k]
            if cur == k or (node_cut[b], peak_value[b]) > (node_cut[cur], peak_value[cur]):
                best[k] = b
    kept = []
    for p in (k for k in range(n_nodes) if not children[k]):
        height = thr[node_cut[p]]
        a, merge = parent[p], 0.0
        while a >= 0:
            if best[a] != p:
                merge = thr[node_cut[a]]
                break
            a = parent[a]
        if height >= params.peak_min_level * vmax and height - merge >= params.peak_min_prominence * vmax:
            kept.append(p)
    if not kept:
        kept = [int(best[int(np.argmax(node_cut))])]
    kept_set = set(kept)
    n_kept_below = np.zeros(n_nodes, dtype=np.int64)
    for k in top_down:
        n_kept_below[k] += int(k in kept_set)
        if parent[k] >= 0:
            n_kept_below[parent[k]] += n_kept_below[k]
    out: dict[str, list] = {k: [] for k in ("level", "votes", "bmin", "bmax", "n_voxels", "score")}
    for p in kept:
        height = thr[node_cut[p]]
        box_node, a = p, int(parent[p])
        while a >= 0 and n_kept_below[a] == 1 and thr[node_cut[a]] >= params.peak_extent * height:
            box_node, a = a, int(parent[a])
        lo, hi = _box(voxel_centers(ijk_all[node_vox[box_node]], s), s)
        out["bmin"].append(lo)
        out["bmax"].append(hi)
        out["level"].append(height / vmax)
        out["votes"].append(int(counts[node_vox[p]].max()))
        out["n_voxels"].append(len(node_vox[box_node]))
        out["score"].append(float(peak_value[p]))
    return _peak_columns(out, weighted)


def _peak_columns(out: dict[str, list], weighted: bool) -> Candidates:
    """The kept peaks' candidates (lists of one value per peak) as arrays."""
    return (
        np.asarray(out["level"], dtype=np.float64),
        np.asarray(out["votes"], dtype=np.int64),
        np.asarray(out["bmin"]).reshape(-1, 3),
        np.asarray(out["bmax"]).reshape(-1, 3),
        np.asarray(out["n_voxels"], dtype=np.int64),
        np.asarray(out["score"]) if weighted else None,
    )


def _tag_proposals(
    tag: str, rows: np.ndarray, weights: np.ndarray, fv: FrustumVoxels, params: LocalizationOptions
) -> dict[str, np.ndarray] | None:
    """Proposal columns of one tag (ranked, suppressed), or None when it has none."""
    votes_ = count_votes(rows, weights, fv, params)
    if votes_ is None:
        return None
    ijk_all = fv.voxel_ijk[votes_.voxels]
    if params.suppression == "peaks":
        cand = _peak_proposals(votes_, ijk_all, params)
    else:
        cand = _level_proposals(votes_, ijk_all, params)
    if cand is None:
        return None
    return _rank(cand, params)


def _rank(cand: Candidates, params: LocalizationOptions) -> dict[str, np.ndarray]:
    """The proposal columns of a tag's candidates: ranked, boxes grown by ``box_margin_m``."""
    levels, votes, bmin, bmax, n_voxels, score = cand
    sort_keys = [bmin[:, 2], bmin[:, 1], bmin[:, 0], -n_voxels]
    if score is not None:
        sort_keys.append(-score)
    sort_keys.append(-votes)
    rank = np.lexsort(tuple(sort_keys))
    margin = float(params.box_margin_m)
    out = {
        "level": levels[rank],
        "votes": votes[rank],
        "bmin": bmin[rank] - margin,
        "bmax": bmax[rank] + margin,
        "n_voxels": n_voxels[rank],
    }
    if score is not None:
        out["score"] = score[rank]
    return out


def _to_table(results: Sequence[tuple[str, dict]], weighted: bool) -> pa.Table:
    tags: list[str] = []
    pids: list[str] = []
    cols: dict[str, list] = {k: [] for k in ("votes", "level", "bmin", "bmax", "n_voxels", "score")}
    weighted = weighted or any("score" in r for _, r in results)
    for tag, r in results:
        n = len(r["level"])
        tags.extend([tag] * n)
        pids.extend(f"{tag}#{k}" for k in range(n))
        for k in ("votes", "level", "bmin", "bmax", "n_voxels"):
            cols[k].append(r[k])
        if weighted:
            # a tag scored by votes (a region tag under region_score="votes") has no score
            cols["score"].append(r.get("score", np.full(n, np.nan)))

    def cat(k: str, dtype, shape=(0,)):
        return np.concatenate(cols[k]).astype(dtype) if cols[k] else np.zeros(shape, dtype=dtype)

    bmin, bmax = cat("bmin", np.float64, (0, 3)), cat("bmax", np.float64, (0, 3))
    arr = artifacts.arrow_array  # from buffers: pa.array imports pandas (0.15-0.2 s of `tagmap localize`)
    data = {
        "tag": arr(tags),
        "proposal_id": arr(pids),
        "votes": arr(cat("votes", np.int32)),
        "level": arr(cat("level", np.float32)),
        "xmin": arr(bmin[:, 0]),
        "ymin": arr(bmin[:, 1]),
        "zmin": arr(bmin[:, 2]),
        "xmax": arr(bmax[:, 0]),
        "ymax": arr(bmax[:, 1]),
        "zmax": arr(bmax[:, 2]),
        "n_voxels": arr(cat("n_voxels", np.int32)),
    }
    if weighted:
        data["score"] = arr(cat("score", np.float32))
    return artifacts.conform(pa.Table.from_arrays(list(data.values()), names=list(data)), "proposals")


def empty_proposals(weighted: bool = False) -> pa.Table:
    return _to_table([], weighted)


def _needs_all_views(params: LocalizationOptions, tags: Iterable[str]) -> bool:
    """True when some tag is scored by the ratio, which needs every kept view's voxels."""
    regions = params.region_tag_set()
    return any((params.region_score if t in regions else params.score) == "ratio" for t in tags)


def localize_all(
    tm: TagMap,
    params: LocalizationOptions | None = None,
    progress: bool = False,
    tags: Iterable[str] | None = None,
    frustum_voxels: FrustumVoxels | None = None,
    *,
    index: Any = None,
    workers: int | None = 1,
    reference: bool = False,
) -> pa.Table:
    """Proposals of every tag of the map (or of ``tags``), rows sorted by tag then rank k.

    Each kept viewpoint's frustum voxels are computed once and shared by all tags (with
    ``score="ratio"``: every kept viewpoint's, tagged or not, since untagged views are the
    negative evidence). Where ``fast.covers(params)``, the fast path computes the same table
    (``index``: a map's ``index.FrustumIndex``; ``workers``: processes over the tags);
    ``reference=True`` or a given ``frustum_voxels`` selects the reference implementation below.
    """
    params = params or LocalizationOptions()
    if frustum_voxels is None and not reference:
        from tagmap.localization import fast

        if fast.covers(params):
            return fast.localize_all_fast(tm, params, progress, tags, index=index, workers=workers)
    tag_list = sorted(tm.unique_tags() if tags is None else set(tags))
    for t in tag_list:
        if t not in tm:
            raise TagmapError(f"tag {t!r} is not in the map")
    selected = {t: _select_rows(tm, t, params) for t in tag_list}
    all_views = _needs_all_views(params, tag_list)
    if frustum_voxels is None:
        if all_views:
            rows = np.flatnonzero(tm.viewpoints.kept)
        else:
            rows = np.concatenate([r for r, _ in selected.values()]) if selected else np.zeros(0, dtype=np.int64)
        frustum_voxels = FrustumVoxels.compute(tm.viewpoints, rows, params, progress=progress)
    elif frustum_voxels.voting_key and frustum_voxels.voting_key != voting_key(params):
        raise TagmapError("the frustum voxels were computed with other voting options than these")
    elif all_views and len(frustum_voxels.ids_of) != int(tm.viewpoints.kept.sum()):
        raise TagmapError("score='ratio' needs the frustum voxels of every kept viewpoint")
    regions = params.region_tag_set()
    region_params = params.for_region() if regions else params
    iterator: Iterable[str] = tag_list
    if progress:
        from tqdm import tqdm

        iterator = tqdm(tag_list, desc="localize tags", unit="tag", file=sys.stderr)
    results = []
    for t in iterator:
        rows, weights = selected[t]
        r = _tag_proposals(t, rows, weights, frustum_voxels, region_params if t in regions else params)
        if r is not None:
            results.append((t, r))
    return _to_table(results, params.weight_by_confidence or params.score == "ratio")


def localize_tag(
    tm: TagMap, tag: str, params: LocalizationOptions | None = None, *, index: Any = None, reference: bool = False
) -> pa.Table:
    """Proposals of one tag (the same rows ``localize_all`` gives for it); ``index``: a map-wide
    ``index.FrustumIndex`` built once (``TagMapTools`` keeps one)."""
    if tag not in tm:
        raise TagmapError(f"tag {tag!r} is not in the map")
    params = params or LocalizationOptions()
    if not reference:
        from tagmap.localization import fast

        if fast.covers(params):
            return fast.localize_tag_fast(tm, tag, params, index=index)
    return localize_all(tm, params, tags=[tag], reference=True)
