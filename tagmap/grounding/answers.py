"""The offline baseline's answers through a map's tools (``tagmap.tools.TagMapTools``): a request's
answer (found, reason, candidates and the goal's ranking), the candidates for a word, how a word
resolves, and ``search_tags``. The ranking itself is ``tagmap.grounding.baseline.Baseline``."""

from __future__ import annotations

from collections.abc import Sequence

from tagmap.grounding.baseline import FOUND_THRESHOLD, N_CANDIDATES, Baseline
from tagmap.grounding.resolver import TagResolver, normalise


def not_found_reason(query: str, best: dict | None, absent: list[dict]) -> str | None:
    """Why no tag of the map serves ``query`` (``best``: its best tag with a region, or None;
    ``absent``: the known things it names that the map lacks), or None when ``best`` does."""
    if best is None:
        return f"no tag of this map with a region fits {query!r}"
    if absent and absent[0]["score"] > best["score"]:
        return (
            f"the request asks for {absent[0]['tag']!r}, which is not a tag of this map; its best tag, "
            f"{best['tag']!r}, scores {best['score']:.2f}"
        )
    if best["score"] < FOUND_THRESHOLD:
        return (
            f"no tag of this map serves {query!r}: the best, {best['tag']!r}, scores {best['score']:.2f}, "
            f"below {FOUND_THRESHOLD:.2f}"
        )
    return None


def candidates(ranking: Sequence[dict], k: int = N_CANDIDATES) -> list[dict]:
    """``[{"tag", "score"}]`` of a ranking (the answers' ``candidates``)."""
    return [{"tag": r["tag"], "score": r["score"]} for r in list(ranking)[:k]]


def plain_rank(resolver: TagResolver, query: str, k: int = N_CANDIDATES) -> list[dict]:
    """Plain MiniLM over tag names: the reference the baseline is measured against."""
    return [{"tag": t, "score": s, "why": []} for t, s in resolver.nearest(str(query), k)]


def baseline_for(tools) -> Baseline:
    """The baseline of a ``TagMapTools`` (kept on it: the embeddings are computed once)."""
    b = getattr(tools, "_baseline", None)
    if b is None:
        counts = tools.tag_map.tag_counts()
        b = Baseline(tools.resolver, counts, int(tools.tag_map.viewpoints.kept.sum()))
        tools._baseline = b
    return b


def answer(tools, query: str, k: int = N_CANDIDATES, ranking: Sequence[dict] | None = None) -> dict:
    """Rank, localize the best tag that has a region and, unless the map has nothing for the
    request, set the goal there. Returns the parts of the ``ask`` dict: answer, found, reason,
    candidates, suggested_tags, goal, path, tool_calls, ranking. A ``ranking`` given (the plain
    reference) is followed as it is: its best tag with a region is the goal."""
    decide = ranking is None
    absent: list[dict] = []
    if ranking is None:
        ranking, absent = baseline_for(tools).ranked(query, k)
    ranking = list(ranking)
    n_calls = 0
    chosen = None
    for cand in ranking:
        loc = tools.call("localize_tag", {"tag": cand["tag"]})
        n_calls += 1
        if loc.get("found") and loc.get("proposals"):
            chosen = (cand, loc)
            break
    suggested = [r["tag"] for r in ranking[:3]]
    cands = candidates(ranking, k)
    reason = not_found_reason(query, chosen[0] if chosen else None, absent) if decide or chosen is None else None
    if chosen is None or reason is not None:
        names = ", ".join(f"{c['tag']} ({c['score']:.2f})" for c in cands[:3]) or "none"
        return {
            "answer": f"Offline baseline (no LLM): not in this map: {reason}. Nearest tags: {names}.",
            "found": False,
            "reason": reason,
            "candidates": cands,
            "suggested_tags": suggested,
            "goal": None,
            "path": None,
            "tool_calls": n_calls,
            "ranking": ranking,
        }
    cand, loc = chosen
    best = loc["proposals"][0]
    goal = tools.call("set_navigation_goal", {"target": best["id"]})
    n_calls += 1
    others = [t for t in suggested if t != cand["tag"]]
    text = (
        f"Offline baseline (no LLM): for {query!r} the best-matching tag is {cand['tag']!r} "
        f"(score {cand['score']:.2f}); its most confident region {best['id']} has {best['votes']} votes "
        f"({loc['n_viewpoints']} viewpoints saw the tag)."
    )
    if goal.get("found") and goal.get("path"):
        text += f" Goal set; the path there is {goal['path']['length_m']:.1f} m."
    elif goal.get("found"):
        text += f" Goal set; {goal.get('message', 'no path from the start')}."
    if others:
        text += f" Other candidates: {', '.join(others)}."
    found = bool(goal.get("found"))
    return {
        "answer": text,
        "found": found,
        "reason": None if found else goal.get("message", "no goal could be set"),
        "candidates": cands,
        "suggested_tags": [cand["tag"]] + others,
        "goal": goal.get("goal") if found else None,
        "path": goal.get("path") if found else None,
        "tool_calls": n_calls,
        "ranking": ranking,
    }


# --- what the tools say with it ------------------------------------------------------------------------
def candidates_for(tools, text: str) -> list[dict]:
    """The map's tags that serve ``text`` best, ``[{tag, score}]`` (a not-found result's)."""
    if not normalise(text) or not tools.resolver.tags:
        return []
    return candidates(baseline_for(tools).rank(text, N_CANDIDATES))


def resolve(tools, word: str, res):
    """A resolver's answer ``res`` for ``word``, else the tag the word names in the tag knowledge
    (method ``synonym``), else ``res``."""
    if res.found or not normalise(word):
        return res
    from tagmap.grounding.resolver import Resolution

    used = baseline_for(tools).named_by(word)
    return res if used is None else Resolution(word, used, "synonym", None, res.nearest)


def search(tools, text: str, k: int) -> dict:
    """``search_tags``: the ``k`` best tags by the baseline's score (with the names' cosine as
    ``similarity``), ``found``, ``reason`` and ``candidates`` as an ``ask`` answer has them."""
    if not tools.resolver.tags:
        return {"found": False, "query": text, "reason": "the map has no tags", "candidates": [], "results": []}
    counts = tools.tag_map.tag_counts()
    ranking, absent = baseline_for(tools).ranked(text, k)
    cos = dict(zip(tools.resolver.tags, tools.resolver.scores(text).tolist()))
    results = [
        {
            "tag": r["tag"],
            "score": r["score"],
            "similarity": round(float(cos[r["tag"]]), 4),
            "n_viewpoints": counts.get(r["tag"], 0),
        }
        for r in ranking
    ]
    reason = not_found_reason(text, ranking[0] if ranking else None, absent)
    return {
        "found": reason is None,
        "query": text,
        "reason": reason,
        "candidates": candidates(ranking),
        "results": results,
    }
