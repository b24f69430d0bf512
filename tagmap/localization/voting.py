"""Voting: a tag's viewpoints vote for the voxels of their frusta; levels select voxels.

A level keeps the voxels with ``votes >= max(1, ceil(level * max_votes))`` (or, with confidence
weighting, a weighted vote of at least ``level`` times the weighted maximum). Levels with the same
vote threshold select the same voxels and are clustered once.

With ``score="ratio"`` (negative evidence, issue 13) the value a level cuts is not the vote but
the lift of the voxel's tag ratio over the tag's base rate: with ``seen`` = the kept viewpoints
(tagged or not) that vote the voxel and ``b`` = the tag's share of all kept viewpoints,
``ratio = (votes + k s) / (seen + k)`` (``k = ratio_prior`` pseudo-views counted at the base rate,
``s = b``, or as untagged, ``s = 0``) and ``lift = max(0, (ratio - b) / (1 - b))``; voxels with
fewer than ``ratio_min_votes`` votes get 0 (they stay in level 0). A voxel that many views saw
without the tag is unlikely to hold it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tagmap.localization.frusta import FrustumVoxels
from tagmap.localization.options import LocalizationOptions
from tagmap.tag_map import TagMap

# A tag's votes are counted with bincount over all voxels when it has more than 1/ratio of
# their number of votes, else by sorting its votes (np.unique); both give the same result.
_BINCOUNT_RATIO = 8


def _select_rows(tm: TagMap, tag: str, params: LocalizationOptions) -> tuple[np.ndarray, np.ndarray]:
    """The kept viewpoint rows of a tag (top-K most confident when asked) and their weights."""
    obs = tm.observations(tag, kept_only=True)
    rows, conf = obs.rows.astype(np.int64), obs.confidence.astype(np.float64)
    if params.top_k is not None and len(rows) > params.top_k:
        # most confident first; unknown confidence last; ties by viewpoint row (deterministic)
        key = np.where(np.isnan(conf), np.inf, -conf)
        pick = np.lexsort((rows, key))[: int(params.top_k)]
        pick.sort()
        rows, conf = rows[pick], conf[pick]
    weights = np.where(np.isnan(conf), 1.0, conf)
    return rows, weights


def _level_threshold(level: float, max_votes: int) -> int:
    return max(1, int(math.ceil(level * max_votes - 1e-9)))


@dataclass
class Votes:
    """The voted voxels of one tag and which of them each vote level selects.

    voxels:         compact voxel ids (into ``FrustumVoxels.voxel_keys``) with at least one vote.
    counts:         unweighted votes per voxel; ``weights``: weighted votes (None unweighted).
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


def count_votes(rows: np.ndarray, weights: np.ndarray, fv: FrustumVoxels, params: LocalizationOptions) -> Votes | None:
    """The votes of a tag's viewpoint ``rows`` (None when they vote for no voxel).

    ``weights`` is the per-voxel value the levels cut when it is not the vote count: the
    confidence-weighted votes, or with ``score="ratio"`` the lift (module docstring).
    """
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
        if params.weight_by_confidence:
            w = np.bincount(ids, weights=np.repeat(weights, [len(p) for p in parts]), minlength=n_grid)[uniq]
    else:
        uniq, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
        if params.weight_by_confidence:
            w = np.bincount(inverse, weights=np.repeat(weights, [len(p) for p in parts]), minlength=len(uniq))
    max_votes = int(counts.max())
    if params.score == "ratio":
        w = ratio_lift(counts if w is None else w, counts, uniq, len(rows), fv, params)
    thresholds = [_level_threshold(level, max_votes) for level in params.levels]
    if w is not None:
        w_max = float(w.max())
        member = np.stack(
            [(w >= level * w_max * (1 - 1e-9)) & (w > 0) if level > 0 else (counts >= 1) for level in params.levels]
        )
        layer_of_level = np.arange(len(params.levels))
    else:
        # levels with the same vote threshold (few viewpoints) select the same voxels: cluster once
        distinct, layer_of_level = np.unique(np.asarray(thresholds), return_inverse=True)
        member = counts[None, :] >= distinct[:, None]
    return Votes(uniq, counts, w, thresholds, member, layer_of_level)


def ratio_lift(
    votes: np.ndarray,
    counts: np.ndarray,
    voxels: np.ndarray,
    n_tagged: int,
    fv: FrustumVoxels,
    params: LocalizationOptions,
) -> np.ndarray:
    """The negative-evidence score of a tag's voxels (module docstring); ``votes`` may be weighted."""
    n_views = len(fv.ids_of)
    base = min(n_tagged / max(1, n_views), 0.999)
    shrink = base if params.ratio_shrink == "base" else 0.0
    seen = fv.seen_counts()[voxels].astype(np.float64)
    ratio = (np.asarray(votes, dtype=np.float64) + params.ratio_prior * shrink) / (seen + params.ratio_prior)
    lift = np.clip((ratio - base) / (1.0 - base), 0.0, None)
    lift = np.where(counts >= params.ratio_min_votes, lift, 0.0)
    if not (lift > 0).any():
        # no voxel has the votes or the lift: fall back to the vote share, so the tag keeps proposals
        lift = counts / float(counts.max()) * 1e-6
    return lift
