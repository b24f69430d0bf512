"""What a localization engine is: the interface ``proposals`` drives, and the rules every engine follows.

``proposals.localize_all`` (the one API module) does the dispatch: it checks the tags, picks each
tag's viewpoints (kept, ``top_k``) and its settings (object or region: a :class:`TagRecipe`),
asks an engine for the tag's candidates, then suppresses, ranks and builds the table. An engine
(:class:`Engine`) only turns a tag's viewpoints into candidates:

- ``prepare(viewpoints, rows, voting)``: the frusta of those viewpoints for the voting settings,
  computed once and shared by every tag (the engine's *state*: the grid engine's
  ``index.FrustumIndex``); ``serves(state, viewpoints, rows, voting)`` says whether a state can be
  reused; ``check(state, viewpoints, rows)`` raises the too-many-voxels refusal for rows that use
  an oversized frustum;
- ``candidates(state, rows, weights, recipe, views)``: the tag's :class:`Candidates` (None when its
  viewpoints vote no voxel): under a level suppression every level's clusters (unsuppressed),
  under ``suppression="peaks"`` the kept vote peaks. ``views`` are the rows of every kept
  viewpoint when the recipe scores by the ratio (its negative evidence), else None.

The library's engine is the grid engine (``fast.GridEngine``); the reference implementation it is
checked against lives in ``tests/localization_reference.py``. Neither imports the other: both
import this module (the rules below: level thresholds, peak cuts, boxes, the ratio score) and the
geometry they share (``grid``, ``frusta``, ``clustering``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from tagmap.localization.options import LEVEL_SUPPRESSIONS, LocalizationOptions, PeakOptions
from tagmap.viewpoints import ViewpointTable

# "<" on the integer grid: voxel-centre distances are square roots of integers, so "< eps" is
# "<= eps" with eps just below itself (grid.neighbour_offsets has a 1e-9 tolerance)
_STRICT = 1 - 1e-6


class Candidates(NamedTuple):
    """A tag's candidate proposals, one entry per candidate (not yet suppressed or ranked)."""

    level: np.ndarray  # float64: the normalized level (a peak: its height over the maximum)
    votes: np.ndarray  # int: the level's vote threshold (a peak: its largest vote)
    bmin: np.ndarray  # (n, 3) float64 box corners
    bmax: np.ndarray
    n_voxels: np.ndarray  # int
    score: np.ndarray | None  # float64: the largest value the levels cut (weighted / ratio), else None

    @classmethod
    def concat(cls, parts: Sequence[Candidates], weighted: bool) -> Candidates | None:
        """The candidates of several levels in one (None when there are none)."""
        if not parts:
            return None
        level, votes, bmin, bmax, n_voxels = (
            np.concatenate([getattr(p, k) for p in parts]) for k in ("level", "votes", "bmin", "bmax", "n_voxels")
        )
        score = np.concatenate([p.score for p in parts if p.score is not None]) if weighted else None
        return cls(level, votes, bmin, bmax, n_voxels, score)

    @classmethod
    def of_peaks(cls, peaks: Sequence[tuple[float, int, np.ndarray, np.ndarray, int, float]], weighted: bool):
        """Candidates from one (level, votes, bmin, bmax, n_voxels, score) tuple per kept peak."""
        level, votes, bmin, bmax, n_voxels, score = (list(c) for c in zip(*peaks)) if peaks else ([],) * 6
        return cls(
            np.asarray(level, dtype=np.float64),
            np.asarray(votes, dtype=np.int64),
            np.asarray(bmin).reshape(-1, 3),
            np.asarray(bmax).reshape(-1, 3),
            np.asarray(n_voxels, dtype=np.int64),
            np.asarray(score) if weighted else None,
        )

    def take(self, keep: np.ndarray) -> Candidates:
        """The candidates at ``keep`` (a mask or indices)."""
        score = None if self.score is None else self.score[keep]
        return Candidates(
            self.level[keep], self.votes[keep], self.bmin[keep], self.bmax[keep], self.n_voxels[keep], score
        )


@dataclass(frozen=True)
class RatioRule:
    """``score="ratio"``'s settings (``VotingOptions.ratio_*``)."""

    prior: float
    shrink: str
    min_votes: int


@dataclass(frozen=True)
class TagRecipe:
    """How one tag is localized, resolved once per call from ``LocalizationOptions`` (object tags
    and region tags get one each: ``recipes``). Engines read the voting and clustering fields; the
    suppression, explain ratio and box margin are the API module's."""

    weighted: bool  # votes weighted by confidence (weight_by_confidence)
    ratio: RatioRule | None  # score="ratio", else None (votes)
    eps_cells: float  # DBSCAN's radius in voxels, for the eps rule
    min_samples: int
    suppression: str
    levels: tuple[float, ...]  # the level suppressions' levels
    peaks: PeakOptions | None  # suppression="peaks": the peak settings, else None
    explain_ratio: float
    box_margin_m: float

    @property
    def scored(self) -> bool:
        """Whether the candidates carry a score (weighted or ratio)."""
        return self.weighted or self.ratio is not None


def eps_cells(dbscan_eps_m: float, voxel_size_m: float, rule: str) -> float:
    """The DBSCAN radius in voxels, for the neighbourhood rule at exactly eps ("<" or "<=")."""
    eps = dbscan_eps_m / voxel_size_m
    return eps * _STRICT if rule == "<" else eps


def recipe(params: LocalizationOptions) -> TagRecipe:
    """The recipe of ``params`` (``params.for_region()`` gives the region tags' one)."""
    v, c = params.voxel_voting, params.clustering
    ratio = RatioRule(v.ratio_prior, v.ratio_shrink, v.ratio_min_votes) if v.score == "ratio" else None
    return TagRecipe(
        weighted=v.weight_by_confidence,
        ratio=ratio,
        eps_cells=eps_cells(c.dbscan_eps_m, v.voxel_size_m, c.dbscan_eps_rule),
        min_samples=int(c.dbscan_min_samples),
        suppression=c.suppression,
        levels=c.levels,
        peaks=None if c.suppression in LEVEL_SUPPRESSIONS else params.peaks,
        explain_ratio=c.explain_ratio,
        box_margin_m=c.box_margin_m,
    )


class Engine(Protocol):
    """The interface of a localization engine (the module docstring)."""

    def prepare(self, viewpoints: ViewpointTable, rows: np.ndarray, voting: Any, progress: bool = False) -> Any: ...

    def serves(self, state: Any, viewpoints: ViewpointTable, rows: np.ndarray, voting: Any) -> bool: ...

    def check(self, state: Any, viewpoints: ViewpointTable, rows: np.ndarray) -> None: ...

    def candidates(
        self, state: Any, rows: np.ndarray, weights: np.ndarray, recipe: TagRecipe, views: np.ndarray | None
    ) -> Candidates | None: ...


# --- the rules every engine follows --------------------------------------------------------------
def level_threshold(level: float, max_votes: int) -> int:
    """A level keeps the voxels with votes >= max(1, ceil(level * max_votes)) (computed so that
    0.1 * 30 is 3, not 4); that integer is the proposal's ``votes``."""
    return max(1, int(math.ceil(level * max_votes - 1e-9)))


def value_cut(value: np.ndarray, threshold: float) -> np.ndarray:
    """The voxels whose value (weighted votes, ratio lift) reaches ``threshold`` (a hair below it:
    float sums), and is positive."""
    return (value >= threshold * (1 - 1e-9)) & (value > 0)


def peak_cuts(max_votes: int, value_max: float, weighted: bool, n_cuts: int) -> np.ndarray:
    """The thresholds the peak tree cuts the vote field at, ascending: every integer vote count,
    or ``n_cuts`` of them spread from 1 to the maximum; on a value (weighted votes, ratio lift)
    ``n_cuts`` equal steps from 0 (cut 0 holds every voted voxel)."""
    if weighted:
        return value_max * np.arange(n_cuts) / n_cuts
    thr = np.arange(1, max_votes + 1, dtype=np.float64)
    if len(thr) > n_cuts:
        thr = np.unique(np.ceil(np.linspace(1, max_votes, n_cuts)))
    return thr


def cell_boxes(lo: np.ndarray, hi: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (n, 3) from inclusive voxel index ranges: the extent of the voxel centres, padded by half
    a voxel only on axes of zero extent (the authors' code)."""
    s = voxel_size_m
    bmin = (np.asarray(lo, dtype=np.float64) + 0.5) * s
    bmax = (np.asarray(hi, dtype=np.float64) + 0.5) * s
    flat = bmax - bmin <= 1e-12
    return np.where(flat, bmin - s / 2, bmin), np.where(flat, bmax + s / 2, bmax)


def ratio_lift(
    votes: np.ndarray, counts: np.ndarray, seen: np.ndarray, n_tagged: int, n_views: int, rule: RatioRule
) -> np.ndarray:
    """``score="ratio"`` (negative evidence) of a tag's voted voxels: with ``seen`` the kept
    viewpoints (tagged or not) voting each voxel and ``b`` the tag's share of all kept viewpoints,
    ``ratio = (votes + k s) / (seen + k)`` (``k`` prior pseudo-views at the base rate, ``s = b``, or
    untagged, ``s = 0``) and ``lift = max(0, (ratio - b) / (1 - b))``; voxels with fewer than
    ``min_votes`` votes get 0. When no voxel lifts, the vote share (times 1e-6) keeps the tag's
    proposals. ``votes`` may be weighted."""
    base = min(n_tagged / max(1, n_views), 0.999)
    shrink = base if rule.shrink == "base" else 0.0
    ratio = (np.asarray(votes, dtype=np.float64) + rule.prior * shrink) / (
        np.asarray(seen, dtype=np.float64) + rule.prior
    )
    lift = np.clip((ratio - base) / (1.0 - base), 0.0, None)
    lift = np.where(counts >= rule.min_votes, lift, 0.0)
    if not (lift > 0).any():
        lift = counts / float(counts.max()) * 1e-6
    return lift
