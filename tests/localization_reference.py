"""The reference localization engine: the oracle the grid engine (tagmap.localization.fast) is
checked against. It was the library's first implementation (issues 2 and 13) and moved here once
the grid engine ran every option (issue 19).

It implements ``tagmap.localization.engine.Engine`` the plain way: each viewpoint's frustum voxels
one viewpoint at a time (``frustum_voxel_ijk``: the cells of the frustum's bounding box, tested
vectorised; surface voting's band through ``frusta.surface_mask``), kept as compact voxel ids
(``FrustumVoxels``); a tag's votes by ``np.unique`` / ``np.bincount`` over its viewpoints' ids
(``count_votes``); every level (or every peak cut) clustered by ``clustering.multi_level_dbscan`` on
the voted voxels; the peak tree built over every cut (``peak_proposals``). The rules it shares with
the grid engine (level thresholds, peak cuts, boxes, the ratio score) are ``engine``'s.

    localize_all(tm, params, engine=ReferenceEngine())   # through the one API (tagmap.localization)
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from tagmap.localization.clustering import multi_level_dbscan
from tagmap.localization.engine import (
    Candidates,
    TagRecipe,
    cell_boxes,
    level_threshold,
    peak_cuts,
    ratio_lift,
    value_cut,
)
from tagmap.localization.frusta import (
    effective_planes,
    frustum_voxel_estimate,
    surface_far,
    surface_mask,
    too_many_voxels,
)
from tagmap.localization.grid import pack_keys, unpack_keys
from tagmap.localization.options import PeakOptions, VotingOptions
from tagmap.viewpoints import ViewpointTable

# Cells tested at once when enumerating a frustum's bounding box (bounds temporary memory).
_CHUNK_CELLS = 1 << 20
# A tag's votes are counted with bincount over all voxels when it has more than 1/ratio of
# their number of votes, else by sorting its votes (np.unique); both give the same result.
_BINCOUNT_RATIO = 8


class ReferenceEngine:
    """``engine.Engine``, the plain way (the module docstring)."""

    name = "reference"

    def prepare(
        self, viewpoints: ViewpointTable, rows: np.ndarray, voting: VotingOptions, progress: bool = False
    ) -> FrustumVoxels:
        return FrustumVoxels.compute(viewpoints, rows, voting, progress=progress)

    def serves(self, state, viewpoints, rows, voting) -> bool:
        return (
            isinstance(state, FrustumVoxels)
            and state.frusta_key == voting.frusta_key()
            and all(int(r) in state.ids_of for r in rows)
        )

    def check(self, state, viewpoints, rows) -> None:
        pass  # FrustumVoxels.compute refused an oversized frustum of any of its rows

    def candidates(self, state, rows, weights, recipe: TagRecipe, views) -> Candidates | None:
        votes = count_votes(rows, weights, state, recipe, views)
        if votes is None:
            return None
        ijk = state.voxel_ijk[votes.voxels]
        if recipe.peaks is not None:
            return peak_proposals(votes, ijk, recipe.peaks, recipe.eps_cells, recipe.min_samples, state.voxel_size_m)
        return level_proposals(votes, ijk, recipe, state.voxel_size_m)


# --- frusta ----------------------------------------------------------------------------------------
def frustum_voxel_ijk(viewpoints: ViewpointTable, r: int, near: float, far: float, voxel_size_m: float) -> np.ndarray:
    """(n, 3) indices of the global-grid voxels whose centres lie in one frustum, sorted (i, j, k).

    A centre X is inside when, with ``X_cam = R^T (X - t)``: ``near <= z <= far``,
    ``0 <= fx x / z + cx <= width`` and ``0 <= fy y / z + cy <= height``. Only the cells of the
    frustum's bounding box are tested, a slab of cells at a time (viewpoint ``r``'s pose and
    intrinsics, between ``near`` and ``far``).
    """
    s = float(voxel_size_m)
    if not (far > near):
        return np.zeros((0, 3), dtype=np.int64)
    T_world_cam = viewpoints.T_world_cam[r]
    fx, fy, cx, cy = viewpoints.fx[r], viewpoints.fy[r], viewpoints.cx[r], viewpoints.cy[r]
    width, height = int(viewpoints.width[r]), int(viewpoints.height[r])
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    px = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=np.float64)
    rays = np.column_stack([(px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy, np.ones(4)])
    corners_cam = np.concatenate([rays * near, rays * far])
    corners = corners_cam @ R.T + t
    lo = np.ceil(corners.min(0) / s - 0.5).astype(np.int64)
    hi = np.floor(corners.max(0) / s - 0.5).astype(np.int64)
    if np.any(hi < lo):
        return np.zeros((0, 3), dtype=np.int64)
    Rt = R.T
    # camera coordinates of cell centres, separable per axis:
    # X_cam = Rt[:, 0] cx_i + Rt[:, 1] cy_j + Rt[:, 2] cz_k - Rt t
    ci = (np.arange(lo[0], hi[0] + 1) + 0.5) * s
    cj = (np.arange(lo[1], hi[1] + 1) + 0.5) * s
    ck = (np.arange(lo[2], hi[2] + 1) + 0.5) * s
    offset = -Rt @ t
    nj, nk = len(cj), len(ck)
    slab = max(1, _CHUNK_CELLS // max(1, nj * nk))
    parts = []
    for a in range(0, len(ci), slab):
        ii = ci[a : a + slab]
        cam = [
            Rt[r, 0] * ii[:, None, None] + Rt[r, 1] * cj[None, :, None] + Rt[r, 2] * ck[None, None, :] + offset[r]
            for r in range(3)
        ]
        x, y, z = cam
        inside = (z >= near) & (z <= far)
        u = fx * x + cx * z
        inside &= (u >= 0) & (u <= width * z)
        v = fy * y + cy * z
        inside &= (v >= 0) & (v <= height * z)
        idx = np.nonzero(inside)
        if len(idx[0]):
            parts.append(np.column_stack([idx[0] + lo[0] + a, idx[1] + lo[1], idx[2] + lo[2]]))
    if not parts:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(parts).astype(np.int64)


@dataclass
class FrustumVoxels:
    """Frustum voxels of a set of viewpoints, computed once and shared by every tag.

    ``voxel_keys`` are the sorted unique keys of all frusta (the compact voxel ids index it);
    ``ids_of[row]`` are a viewpoint's compact voxel ids (sorted); ``frusta_key``: the voting
    settings they were computed for (``VotingOptions.frusta_key``).
    """

    voxel_size_m: float
    voxel_keys: np.ndarray
    voxel_ijk: np.ndarray
    ids_of: dict[int, np.ndarray] = field(default_factory=dict)
    frusta_key: tuple = ()

    def seen_counts(self, views: Iterable[int]) -> np.ndarray:
        """Per voxel id, how many of the viewpoints ``views`` vote it (``score="ratio"``)."""
        parts = [self.ids_of[int(r)] for r in views]
        ids = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        return np.bincount(ids, minlength=len(self.voxel_keys))

    @classmethod
    def compute(
        cls, viewpoints: ViewpointTable, rows: Iterable[int], voting: VotingOptions, progress: bool = False
    ) -> FrustumVoxels:
        rows = np.unique(np.asarray(list(rows), dtype=np.int64))
        near, far = effective_planes(viewpoints, voting.far_cap_m)
        s = voting.voxel_size_m
        need = frustum_voxel_estimate(
            viewpoints.fx[rows],
            viewpoints.fy[rows],
            viewpoints.width[rows],
            viewpoints.height[rows],
            near[rows],
            far[rows],
            s,
        )
        too_big = np.flatnonzero(need > voting.max_frustum_voxels)
        if len(too_big):
            r = rows[too_big[0]]
            raise too_many_voxels(
                viewpoints.viewpoint_id[r], len(too_big) - 1, far[r], need[too_big[0]], s, voting.max_frustum_voxels
            )
        ends = surface_far(viewpoints, rows, far[rows], voting)
        keys_per_row = []
        iterator: Iterable[int] = range(len(rows))
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, desc="frustum voxels", unit="view", file=sys.stderr)
        for p in iterator:
            r = int(rows[p])
            ijk = frustum_voxel_ijk(viewpoints, r, near[r], ends[p], s)
            keep = surface_mask(viewpoints, r, ijk, voting)
            if keep is not None:
                ijk = ijk[keep]
            keys_per_row.append(pack_keys(ijk))
        lengths = np.array([len(k) for k in keys_per_row], dtype=np.int64)
        all_keys = np.concatenate(keys_per_row) if keys_per_row else np.zeros(0, dtype=np.int64)
        voxel_keys, inverse = np.unique(all_keys, return_inverse=True)
        inverse = inverse.astype(np.int32 if len(voxel_keys) < 2**31 else np.int64)
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        ids_of = {int(r): inverse[bounds[i] : bounds[i + 1]] for i, r in enumerate(rows)}
        return cls(s, voxel_keys, unpack_keys(voxel_keys), ids_of, voting.frusta_key())


# --- votes -----------------------------------------------------------------------------------------
@dataclass
class Votes:
    """The voted voxels of one tag and which of them each vote level selects.

    voxels:         compact voxel ids (into ``FrustumVoxels.voxel_keys``) with at least one vote.
    counts:         unweighted votes per voxel; ``weights``: the value the levels cut (weighted
                    votes and/or the ratio lift; None: the counts).
    thresholds:     per level, the integer vote threshold (the ``votes`` column of its proposals).
    member:         (layers, voxels) bool: the voxels each distinct layer selects.
    layer_of_level: per level, its row of ``member``.
    """

    voxels: np.ndarray
    counts: np.ndarray
    weights: np.ndarray | None
    thresholds: list[int]
    member: np.ndarray
    layer_of_level: np.ndarray


def count_votes(rows, weights, fv: FrustumVoxels, recipe: TagRecipe, views=None) -> Votes | None:
    """The votes of a tag's viewpoint ``rows`` (None when they vote for no voxel)."""
    if len(rows) == 0:
        return None
    parts = [fv.ids_of[int(r)] for r in rows]
    ids = np.concatenate(parts)
    if len(ids) == 0:
        return None
    n_grid = len(fv.voxel_keys)
    w = None
    if len(ids) * _BINCOUNT_RATIO > n_grid:
        # many votes: counting over all the map's voxels beats sorting the votes
        full = np.bincount(ids, minlength=n_grid)
        uniq = np.flatnonzero(full)
        counts = full[uniq]
        if recipe.weighted:
            w = np.bincount(ids, weights=np.repeat(weights, [len(p) for p in parts]), minlength=n_grid)[uniq]
    else:
        uniq, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
        if recipe.weighted:
            w = np.bincount(inverse, weights=np.repeat(weights, [len(p) for p in parts]), minlength=len(uniq))
    max_votes = int(counts.max())
    if recipe.ratio is not None:
        seen = fv.seen_counts(views)[uniq].astype(np.float64)
        w = ratio_lift(counts if w is None else w, counts, seen, len(rows), len(views), recipe.ratio)
    levels = recipe.levels
    thresholds = [level_threshold(level, max_votes) for level in levels]
    if w is not None:
        w_max = float(w.max())
        member = np.stack([value_cut(w, level * w_max) if level > 0 else (counts >= 1) for level in levels])
        layer_of_level = np.arange(len(levels))
    else:
        # levels with the same vote threshold (few viewpoints) select the same voxels: cluster once
        distinct, layer_of_level = np.unique(np.asarray(thresholds), return_inverse=True)
        member = counts[None, :] >= distinct[:, None]
    return Votes(uniq, counts, w, thresholds, member, layer_of_level)


# --- the level suppressions' candidates ---------------------------------------------------------------
def level_proposals(v: Votes, ijk_all: np.ndarray, recipe: TagRecipe, s: float) -> Candidates | None:
    """The paper's candidates: a DBSCAN per level (unsuppressed, in level order)."""
    w = v.weights
    parts = []
    labels_all = multi_level_dbscan(ijk_all, v.member, recipe.eps_cells, recipe.min_samples)
    for li, level in enumerate(recipe.levels):
        labels = labels_all[v.layer_of_level[li]]
        in_cluster = labels >= 0
        if not in_cluster.any():
            continue
        lab = labels[in_cluster]
        order = np.argsort(lab, kind="stable")
        lab = lab[order]
        cells = ijk_all[in_cluster][order]
        change = np.empty(len(lab), dtype=bool)
        change[0] = True
        np.not_equal(lab[1:], lab[:-1], out=change[1:])
        starts = np.flatnonzero(change)
        bmin, bmax = cell_boxes(
            np.minimum.reduceat(cells, starts, axis=0), np.maximum.reduceat(cells, starts, axis=0), s
        )
        n_vox = np.diff(np.append(starts, len(lab)))
        score = np.maximum.reduceat(w[in_cluster][order], starts) if w is not None else None
        parts.append(
            Candidates(np.full(len(starts), level), np.full(len(starts), v.thresholds[li]), bmin, bmax, n_vox, score)
        )
    return Candidates.concat(parts, w is not None)


# --- the peak tree ----------------------------------------------------------------------------------------
def peak_proposals(
    v: Votes,
    ijk_all: np.ndarray,
    peaks: PeakOptions,
    eps_cells: float,
    min_samples: int,
    s: float,
    dbscan: Callable[..., np.ndarray] = multi_level_dbscan,
) -> Candidates | None:
    """One proposal per vote peak (``suppression="peaks"``): the vote field is cut at
    ``engine.peak_cuts``, each cut clustered, the clusters form a tree (a cluster's parent is the
    cluster one cut lower that holds most of its voxels); leaves are peaks, a peak's prominence is
    its height above the cut where it merges with a higher peak. Peaks at least ``peak_min_level``
    high and ``peak_min_prominence`` prominent (shares of the maximum) are kept; each is boxed by its
    largest cluster on the way down that holds no other kept peak and reaches ``peak_extent`` of the
    peak's height."""
    counts = v.counts
    weighted = v.weights is not None
    value = np.asarray(v.weights if weighted else counts, dtype=np.float64)
    vmax = float(value.max())
    thr = peak_cuts(int(counts.max()), vmax, weighted, int(peaks.peak_levels))
    if not weighted:
        member = value[None, :] >= thr[:, None]
    else:
        member = np.stack([counts >= 1] + [value_cut(value, t) for t in thr[1:]])
    labels = dbscan(ijk_all, member, eps_cells, int(min_samples))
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
        if height >= peaks.peak_min_level * vmax and height - merge >= peaks.peak_min_prominence * vmax:
            kept.append(p)
    if not kept:
        kept = [int(best[int(np.argmax(node_cut))])]
    kept_set = set(kept)
    n_kept_below = np.zeros(n_nodes, dtype=np.int64)
    for k in top_down:
        n_kept_below[k] += int(k in kept_set)
        if parent[k] >= 0:
            n_kept_below[parent[k]] += n_kept_below[k]
    out = []
    for p in kept:
        height = thr[node_cut[p]]
        box_node, a = p, int(parent[p])
        while a >= 0 and n_kept_below[a] == 1 and thr[node_cut[a]] >= peaks.peak_extent * height:
            box_node, a = a, int(parent[a])
        cells = ijk_all[node_vox[box_node]]
        lo, hi = cell_boxes(cells.min(axis=0)[None], cells.max(axis=0)[None], s)
        with np.errstate(invalid="ignore", divide="ignore"):
            level = height / vmax
        out.append((level, int(counts[node_vox[p]].max()), lo[0], hi[0], len(node_vox[box_node]), float(peak_value[p])))
    return Candidates.of_peaks(out, weighted)
