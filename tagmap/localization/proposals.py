"""Proposals: clusters of voted voxels become boxes, suppressed, ranked and given ids.

For each normalized vote level the selected voxels are clustered with DBSCAN; each cluster gives
an axis-aligned box (the extent of its voxel centres, padded by half a voxel only on axes of zero
extent). A proposal whose box contains the box of a proposal of a higher level is removed (equal
boxes count as containing; the higher level survives). Proposal ids are ``f"{tag}#{k}"``, ``k``
ranked by votes desc, (score desc when weighting,) n_voxels desc, then (xmin, ymin, zmin).
``localize_tag`` equals the tag's rows of ``localize_all``.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from tagmap import artifacts
from tagmap.errors import TagmapError
from tagmap.localization.clustering import multi_level_dbscan
from tagmap.localization.frusta import FrustumVoxels
from tagmap.localization.grid import voxel_centers
from tagmap.localization.options import LocalizationOptions
from tagmap.localization.voting import _select_rows, count_votes
from tagmap.tag_map import TagMap

_COLUMNS = ("tag", "proposal_id", "votes", "level", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "n_voxels")


def _tag_proposals(
    tag: str, rows: np.ndarray, weights: np.ndarray, fv: FrustumVoxels, params: LocalizationOptions
) -> dict[str, np.ndarray] | None:
    """Proposal columns of one tag (ranked, suppressed), or None when it has none."""
    votes_ = count_votes(rows, weights, fv, params)
    if votes_ is None:
        return None
    uniq, w, thresholds, layer_of_level = votes_.voxels, votes_.weights, votes_.thresholds, votes_.layer_of_level
    s = params.voxel_size_m
    eps_cells = params.dbscan_eps_m / s
    found: dict[str, list] = {k: [] for k in ("level", "votes", "bmin", "bmax", "n_voxels", "score")}
    ijk_all = fv.voxel_ijk[uniq]
    labels_all = multi_level_dbscan(ijk_all, votes_.member, eps_cells, int(params.dbscan_min_samples))
    for li, level in enumerate(params.levels):
        thr = thresholds[li]
        labels = labels_all[layer_of_level[li]]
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
        found["votes"].append(np.full(len(starts), thr))
        found["bmin"].append(bmin)
        found["bmax"].append(bmax)
        found["n_voxels"].append(n_vox)
        if w is not None:
            found["score"].append(np.maximum.reduceat(w[in_cluster][order], starts))
    if not found["level"]:
        return None
    levels = np.concatenate(found["level"])
    votes = np.concatenate(found["votes"])
    bmin = np.concatenate(found["bmin"])
    bmax = np.concatenate(found["bmax"])
    n_voxels = np.concatenate(found["n_voxels"])
    score = np.concatenate(found["score"]) if w is not None else None
    # containment suppression: p dies when it contains the box of any proposal of a higher level
    tol = 1e-9
    contains = np.all(bmin[:, None, :] <= bmin[None, :, :] + tol, axis=2) & np.all(
        bmax[:, None, :] >= bmax[None, :, :] - tol, axis=2
    )
    higher = levels[None, :] > levels[:, None]
    keep = ~np.any(contains & higher, axis=1)
    levels, votes, bmin, bmax, n_voxels = levels[keep], votes[keep], bmin[keep], bmax[keep], n_voxels[keep]
    if score is not None:
        score = score[keep]
    sort_keys = [bmin[:, 2], bmin[:, 1], bmin[:, 0], -n_voxels]
    if score is not None:
        sort_keys.append(-score)
    sort_keys.append(-votes)
    rank = np.lexsort(tuple(sort_keys))
    out = {
        "level": levels[rank],
        "votes": votes[rank],
        "bmin": bmin[rank],
        "bmax": bmax[rank],
        "n_voxels": n_voxels[rank],
    }
    if score is not None:
        out["score"] = score[rank]
    return out


def _to_table(results: Sequence[tuple[str, dict]], weighted: bool) -> pa.Table:
    tags: list[str] = []
    pids: list[str] = []
    cols: dict[str, list] = {k: [] for k in ("votes", "level", "bmin", "bmax", "n_voxels", "score")}
    for tag, r in results:
        n = len(r["level"])
        tags.extend([tag] * n)
        pids.extend(f"{tag}#{k}" for k in range(n))
        for k in ("votes", "level", "bmin", "bmax", "n_voxels"):
            cols[k].append(r[k])
        if weighted:
            cols["score"].append(r["score"])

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

    Each kept viewpoint's frustum voxels are computed once and shared by all tags. Where
    ``fast.covers(params)``, the fast path computes the same table (``index``: a map's
    ``index.FrustumIndex``; ``workers``: processes over the tags); ``reference=True`` or a given
    ``frustum_voxels`` selects the reference implementation below.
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
    if frustum_voxels is None:
        rows = np.concatenate([r for r, _ in selected.values()]) if selected else np.zeros(0, dtype=np.int64)
        frustum_voxels = FrustumVoxels.compute(tm.viewpoints, rows, params, progress=progress)
    iterator: Iterable[str] = tag_list
    if progress:
        from tqdm import tqdm

        iterator = tqdm(tag_list, desc="localize tags", unit="tag", file=sys.stderr)
    results = []
    for t in iterator:
        rows, weights = selected[t]
        r = _tag_proposals(t, rows, weights, frustum_voxels, params)
        if r is not None:
            results.append((t, r))
    return _to_table(results, params.weight_by_confidence)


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
