"""Proposals: the one localization API (dispatch, table building, suppression and ranking).

``localize_all`` / ``localize_tag`` check the tags, select each tag's viewpoints (the kept ones
that saw it; the ``top_k`` most confident when asked) and its settings (``engine.TagRecipe``: the
object settings, or the region settings for region tags), let an engine (``engine.Engine``; the
grid engine of ``fast`` unless one is given) turn them into candidates, then:

- **suppression** of the level suppressions (``suppression="peaks"`` candidates are final): the
  paper's ``"contain"`` removes a proposal whose box contains the box of a proposal of a higher
  level (equal boxes count as containing; the higher level survives); ``"explain"`` removes it only
  when the contained higher boxes hold at least ``explain_ratio`` of its voxels; ``"none"`` keeps
  every cluster;
- **ranking**: proposal ids are ``f"{tag}#{k}"``, ``k`` ranked by votes desc, (score desc when the
  table has scores,) n_voxels desc, then (xmin, ymin, zmin); ``box_margin_m`` grows every box;
- **the table**: rows sorted by tag then ``k`` (``artifacts`` schema ``proposals``).

Tags are independent: ``localize_tag`` equals the tag's rows of ``localize_all``, and
``localize_all(workers=N)`` forks N processes over the tags (the engine's state is shared
copy-on-write; results are concatenated in tag order, so they do not depend on N).
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from tagmap.errors import TagmapError
from tagmap.localization.engine import Candidates, Engine, TagRecipe, recipe
from tagmap.localization.fast import GridEngine
from tagmap.localization.options import LocalizationOptions
from tagmap.mapdir import artifacts
from tagmap.tag_map import TagMap

GRID = GridEngine()  # the library's engine
# under this many tags, one process (forking costs more than it saves)
_POOL_MIN_TAGS = 64


# --- what each tag is localized with ----------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    """The settings of one call, resolved once: the recipes of object and region tags, the region
    tags, and the voting settings the engine's frusta depend on."""

    options: LocalizationOptions
    objects: TagRecipe
    regions: TagRecipe
    region_tags: frozenset[str]

    @classmethod
    def of(cls, options: LocalizationOptions) -> Plan:
        return _plan(options)

    def recipe_of(self, tag: str) -> TagRecipe:
        return self.regions if tag in self.region_tags else self.objects

    def needs_all_views(self, tags: Iterable[str]) -> bool:
        """Whether some tag is scored by the ratio (its negative evidence: every kept viewpoint)."""
        return any(self.recipe_of(t).ratio is not None for t in tags)

    @property
    def scored(self) -> bool:
        """Whether the table has a ``score`` column whatever the tags (the object settings score)."""
        return self.objects.scored


@functools.lru_cache(maxsize=32)
def _plan(options: LocalizationOptions) -> Plan:
    """``Plan.of`` (kept per options: a single-tag query should not rebuild the region options)."""
    region_tags = options.region_tag_set()
    objects = recipe(options)
    return Plan(options, objects, recipe(options.for_region()) if region_tags else objects, region_tags)


def select_rows(tm: TagMap, tag: str, top_k: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The kept viewpoint rows of a tag (the ``top_k`` most confident when given) and their vote
    weights (the confidence; unknown = 1)."""
    obs = tm.observations(tag, kept_only=True)
    rows, conf = obs.rows.astype(np.int64), obs.confidence.astype(np.float64)
    if top_k is not None and len(rows) > top_k:
        # most confident first; unknown confidence last; ties by viewpoint row (deterministic)
        key = np.where(np.isnan(conf), np.inf, -conf)
        pick = np.lexsort((rows, key))[: int(top_k)]
        pick.sort()
        rows, conf = rows[pick], conf[pick]
    weights = np.where(np.isnan(conf), 1.0, conf)
    return rows, weights


def map_rows(tm: TagMap, options: LocalizationOptions | None = None) -> np.ndarray:
    """The viewpoints a map-wide frustum index must hold for ``options``: every kept viewpoint that
    saw some tag, or every kept viewpoint when some tag is scored by the ratio."""
    options = options or LocalizationOptions()
    kept = np.flatnonzero(tm.viewpoints.kept).astype(np.int64)
    if Plan.of(options).needs_all_views(tm.unique_tags()):
        return kept
    return tm.tagged_rows(kept_only=True).astype(np.int64)


def build_index(
    tm: TagMap, options: LocalizationOptions | None = None, *, index: Any = None, engine: Engine | None = None
) -> Any:
    """A map-wide engine state (the grid engine's ``index.FrustumIndex``) for ``options``, shared by
    later ``localize_tag`` calls (``TagMapTools`` keeps one): ``index`` when it already serves them."""
    options = options or LocalizationOptions()
    engine = engine or GRID
    rows = map_rows(tm, options)
    if index is not None and engine.serves(index, tm.viewpoints, rows, options.voxel_voting):
        return index
    return engine.prepare(tm.viewpoints, rows, options.voxel_voting)


# --- the API ---------------------------------------------------------------------------------------
def localize_all(
    tm: TagMap,
    params: LocalizationOptions | None = None,
    progress: bool = False,
    tags: Iterable[str] | None = None,
    *,
    index: Any = None,
    workers: int | None = 1,
    engine: Engine | None = None,
) -> pa.Table:
    """Proposals of every tag of the map (or of ``tags``), rows sorted by tag then rank k.

    Each kept viewpoint's frustum is computed once and shared by all tags (with ``score="ratio"``:
    every kept viewpoint's, tagged or not, since untagged views are the negative evidence).
    ``index``: an engine state to reuse (``build_index``; rebuilt when it does not serve these
    options); ``workers``: processes over the tags (None: the usable cores, at most 4);
    ``engine``: another engine (``engine.Engine``; the tests' reference).
    """
    params = params or LocalizationOptions()
    engine = engine or GRID
    tag_list = sorted(tm.unique_tags() if tags is None else set(tags))
    for t in tag_list:
        if t not in tm:
            raise TagmapError(f"tag {t!r} is not in the map")
    plan = Plan.of(params)
    top_k = params.voxel_voting.top_k
    selected = {t: select_rows(tm, t, top_k) for t in tag_list}
    if plan.objects.weighted:
        for t, (_, weights) in selected.items():
            if not np.all(np.isfinite(weights) & (weights >= 0)):
                raise TagmapError(
                    f"tag {t!r}: a confidence is not a probability; weight_by_confidence needs confidences in [0, 1]"
                )
    views = np.flatnonzero(tm.viewpoints.kept).astype(np.int64) if plan.needs_all_views(tag_list) else None
    if views is not None:
        needed = views
    elif selected:
        needed = np.unique(np.concatenate([r for r, _ in selected.values()]))
    else:
        needed = np.zeros(0, dtype=np.int64)
    voting = params.voxel_voting
    if index is None or not engine.serves(index, tm.viewpoints, needed, voting):
        index = engine.prepare(tm.viewpoints, needed, voting, progress=progress)
    engine.check(index, tm.viewpoints, needed)
    work = _Work(engine, index, plan, selected, views)
    return _to_table(work.run(tag_list, workers, progress), plan.scored)


def localize_tag(
    tm: TagMap, tag: str, params: LocalizationOptions | None = None, *, index: Any = None, engine: Engine | None = None
) -> pa.Table:
    """Proposals of one tag (the same rows ``localize_all`` gives for it); ``index``: a map-wide
    engine state built once (``build_index``; ``TagMapTools`` keeps one)."""
    if tag not in tm:
        raise TagmapError(f"tag {tag!r} is not in the map")
    return localize_all(tm, params, tags=[tag], index=index, engine=engine)


def empty_proposals(weighted: bool = False) -> pa.Table:
    return _to_table([], weighted)


# --- per tag, optionally in forked processes -------------------------------------------------------------
@dataclass
class _Work:
    engine: Engine
    state: Any
    plan: Plan
    selected: dict[str, tuple[np.ndarray, np.ndarray]]
    views: np.ndarray | None

    def tag(self, tag: str) -> dict[str, np.ndarray] | None:
        rows, weights = self.selected[tag]
        return tag_columns(self.engine, self.state, rows, weights, self.plan.recipe_of(tag), self.views)

    def tags(self, tags: Sequence[str]) -> list[tuple[str, dict[str, np.ndarray]]]:
        return [(t, r) for t in tags if (r := self.tag(t)) is not None]

    def run(self, tags: list[str], workers: int | None, progress: bool) -> list[tuple[str, dict[str, np.ndarray]]]:
        n_workers = default_workers() if workers is None else max(1, int(workers))
        if len(tags) < _POOL_MIN_TAGS:
            n_workers = 1
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(tags), desc="localize tags", unit="tag", file=sys.stderr)
        results: list[tuple[str, dict[str, np.ndarray]]] = []
        chunk = max(1, min(64, len(tags) // (8 * n_workers)))
        chunks = [tags[a : a + chunk] for a in range(0, len(tags), chunk)] if n_workers > 1 else [[t] for t in tags]
        if n_workers > 1 and "fork" in _mp_methods():
            import multiprocessing as mp

            _POOL["work"] = self
            try:
                with mp.get_context("fork").Pool(n_workers) as pool:
                    for part, names in zip(pool.imap(_pool_tags, chunks), chunks):
                        results.extend(part)
                        if bar is not None:
                            bar.update(len(names))
            finally:
                _POOL.clear()
        else:
            for names in chunks:
                results.extend(self.tags(names))
                if bar is not None:
                    bar.update(len(names))
        if bar is not None:
            bar.close()
        return results


_POOL: dict[str, _Work] = {}  # the forked workers' work (shared copy-on-write)


def _pool_tags(tags: list[str]) -> list[tuple[str, dict[str, np.ndarray]]]:
    return _POOL["work"].tags(tags)


def _mp_methods() -> list[str]:
    import multiprocessing as mp

    return mp.get_all_start_methods()


def default_workers() -> int:
    """Cores this process may use (at most 4)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


# --- suppression and ranking ---------------------------------------------------------------------------
def tag_columns(
    engine: Engine, state: Any, rows: np.ndarray, weights: np.ndarray, recipe: TagRecipe, views: np.ndarray | None
) -> dict[str, np.ndarray] | None:
    """One tag's proposal columns (suppressed, ranked) from an engine's state, or None (tests give
    states of hand-made vote fields: ``index.FrustumIndex.from_cells``)."""
    cand = engine.candidates(state, rows, weights, recipe, views) if len(rows) else None
    if cand is not None and recipe.peaks is None:
        cand = suppress(cand, recipe.suppression, recipe.explain_ratio)
    return None if cand is None else rank(cand, recipe.box_margin_m)


def suppress(cand: Candidates, suppression: str, explain_ratio: float) -> Candidates:
    """The level candidates that survive ``suppression`` (contain / explain / none; the module docstring)."""
    if suppression == "none":
        return cand
    levels, bmin, bmax, n_voxels = cand.level, cand.bmin, cand.bmax, cand.n_voxels
    tol = 1e-9
    contains = np.all(bmin[:, None, :] <= bmin[None, :, :] + tol, axis=2) & np.all(
        bmax[:, None, :] >= bmax[None, :, :] - tol, axis=2
    )
    higher = levels[None, :] > levels[:, None]
    if suppression == "contain":
        # p dies when it contains the box of any proposal of a higher level
        return cand.take(~np.any(contains & higher, axis=1))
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
    return cand.take(explained < explain_ratio)


def rank(cand: Candidates, box_margin_m: float = 0.0) -> dict[str, np.ndarray]:
    """The proposal columns of a tag's candidates: ranked (the module docstring), boxes grown by
    ``box_margin_m``."""
    levels, votes, bmin, bmax, n_voxels, score = cand
    sort_keys = [bmin[:, 2], bmin[:, 1], bmin[:, 0], -n_voxels]
    if score is not None:
        sort_keys.append(-score)
    sort_keys.append(-votes)
    order = np.lexsort(tuple(sort_keys))
    margin = float(box_margin_m)
    out = {
        "level": levels[order],
        "votes": votes[order],
        "bmin": bmin[order] - margin,
        "bmax": bmax[order] + margin,
        "n_voxels": n_voxels[order],
    }
    if score is not None:
        out["score"] = score[order]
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
