"""The offline baseline (``tagmap ask --no-llm``): rank a map's tags by meaning against a request,
without an LLM, and send the robot to the best one.

Score of a tag for a query q (all cosines of all-MiniLM-L6-v2 embeddings):

- ``0.85 * cos(q, use) + 0.15 * cos(q, name)`` when ``data/llm_tag_uses.tsv`` says what the tag
  is for (``microwave: heats up and warms food ...``), else ``cos(q, name)``. A request rarely
  names its goal ("please heat up my lunch"); what a thing is for is closer to it than its name.
  ``cos(q, use)`` is the best of the whole line and each of its comma-separated uses, so a thing
  with several uses is matched on the one that fits;
- ``- 0.5`` for generic tags (``data/llm_generic_tags.txt``: colours, surfaces, scene words,
  verbs such as floor, wall, white, sleep) and for tags seen from 60 % or more of the kept
  viewpoints of a map of at least 10: a tagger emits them everywhere and they are no place to go;
- ``- 0.5`` for what the user already holds: a tag named right after *my / these / this / our /
  your* ("take my phone and charge it": not the phone);
- ``+ 0.15`` for a tag the request names otherwise ("go to the fridge").

``plain_rank`` is the reference it is measured against: ``cos(q, name)`` alone.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tagmap.llm.resolver import TagResolver, normalise
from tagmap.resources import data_dir

DATA_DIR = data_dir()
USES_FILE = DATA_DIR / "llm_tag_uses.tsv"
GENERIC_FILE = DATA_DIR / "llm_generic_tags.txt"

USE_WEIGHT = 0.85
GENERIC_PENALTY = 0.5
HELD_PENALTY = 0.5
MENTION_BONUS = 0.15
UBIQUITOUS_SHARE = 0.6
UBIQUITOUS_MIN_VIEWS = 10

_POSSESSIVE = re.compile(r"\b(?:my|these|this|those|our|your)\s+((?:[a-z][a-z'-]*\s*){1,3})")
_STOP = {
    "and",
    "or",
    "is",
    "are",
    "on",
    "in",
    "to",
    "for",
    "with",
    "it",
    "at",
    "from",
    "of",
    "please",
    "up",
    "down",
    "out",
    "away",
    "off",
    "into",
    "onto",
    "that",
    "which",
    "while",
    "before",
    "after",
}


def read_uses(path: str | Path = USES_FILE) -> dict[str, str]:
    out = {}
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.strip() or line.startswith("#") or "\t" not in line:
            continue
        tag, use = line.split("\t", 1)
        out[normalise(tag)] = use.strip()
    return out


def read_generic(path: str | Path = GENERIC_FILE) -> set[str]:
    return {
        normalise(line)
        for line in Path(path).read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    }


def _stem(word: str) -> str:
    """A plural's singular, roughly (dishes -> dish, bottles -> bottle, batteries -> battery)."""
    if len(word) > 4 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 4 and word.endswith(("ches", "shes", "xes", "sses")):
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith(("ss", "us", "is")):
        return word[:-1]
    return word


def _words(text: str) -> list[str]:
    return [_stem(w) for w in re.findall(r"[a-z][a-z'-]*", text.lower())]


def _contains(seq: list[str], sub: list[str]) -> bool:
    n = len(sub)
    return n > 0 and any(seq[i : i + n] == sub for i in range(len(seq) - n + 1))


def held_phrases(query: str) -> list[list[str]]:
    """The (stemmed) words after my / these / this / our / your, up to a stop word."""
    out = []
    for m in _POSSESSIVE.finditer(query.lower()):
        words = []
        for w in m.group(1).split():
            if w in _STOP:
                break
            words.append(_stem(w))
        if words:
            out.append(words)
    return out


class Baseline:
    """Ranks one map's tags against requests (the tag and use embeddings are computed once)."""

    def __init__(
        self,
        resolver: TagResolver,
        counts: dict[str, int] | None = None,
        n_kept: int = 0,
        uses: dict[str, str] | None = None,
        generic: set[str] | None = None,
    ) -> None:
        self.resolver = resolver
        self.tags = resolver.tags
        self.uses = read_uses() if uses is None else uses
        self.generic = read_generic() if generic is None else generic
        counts = counts or {}
        ubiquitous = {t for t, n in counts.items() if n_kept >= UBIQUITOUS_MIN_VIEWS and n >= UBIQUITOUS_SHARE * n_kept}
        self.generic_mask = np.array([normalise(t) in self.generic or t in ubiquitous for t in self.tags], bool)
        self.use_text = [self.uses.get(normalise(t)) for t in self.tags]
        self._use_emb: tuple[np.ndarray, np.ndarray] | None = None
        self._words = [_words(t) for t in self.tags]

    @staticmethod
    def _split(use: str) -> list[str]:
        """A use line whole, then each of its comma-separated clauses ("towel: dries hands, wipes
        up water" -> the line, "dries hands", "wipes up water")."""
        _head, _, rest = use.partition(":")
        clauses = [c.strip() for c in re.split(r"[,;]", rest) if c.strip()]
        return [use] + (clauses if len(clauses) > 1 else [])

    @property
    def use_embeddings(self) -> tuple[np.ndarray, np.ndarray]:
        """(embeddings of the map's tags' use texts, the tag row of each).

        Every line of the uses table is embedded once per user and model, in
        ``$XDG_CACHE_HOME/tagmap/use_embeddings-<model>-<table hash>.npy`` (the same table serves
        every map), so a map's first query only embeds its tag names."""
        if self._use_emb is None:
            hidden = self.resolver.model.hidden
            table = sorted(self.uses.items())
            texts, keys = [], []
            for key, use in table:
                parts = self._split(use)
                texts += parts
                keys += [key] * len(parts)
            digest = hashlib.sha256(json.dumps(texts).encode()).hexdigest()[:16]
            from tagmap.llm.paths import user_cache_dir

            path = user_cache_dir() / f"use_embeddings-{self.resolver.model.model_id}-{digest}.npy"
            emb = None
            if path.is_file():
                try:
                    a = np.load(path, allow_pickle=False)
                    emb = a if a.shape == (len(texts), hidden) and a.dtype == np.float32 else None
                except (OSError, ValueError):
                    emb = None
            if emb is None:
                emb = self.resolver.encode(texts) if texts else np.zeros((0, hidden), np.float32)
                TagResolver._write_cache(path, emb)
            row_of = {normalise(t): i for i, t in enumerate(self.tags) if self.use_text[i]}
            pick = [j for j, k in enumerate(keys) if k in row_of]
            self._use_emb = (emb[pick], np.asarray([row_of[keys[j]] for j in pick], dtype=np.int64))
        return self._use_emb

    def scores(self, query: str) -> tuple[np.ndarray, list[list[str]]]:
        """(score per tag, reasons per tag)."""
        q = self.resolver.encode([query])[0]
        name = self.resolver.embeddings @ q
        has_use = np.array([u is not None for u in self.use_text], bool)
        emb, owner = self.use_embeddings
        use = np.full(len(self.tags), -1.0, dtype=np.float64)
        np.maximum.at(use, owner, emb @ q)  # the best-fitting use of each tag
        s = np.where(has_use, USE_WEIGHT * use + (1 - USE_WEIGHT) * name, name).astype(np.float64)
        why: list[list[str]] = [[] for _ in self.tags]
        s[self.generic_mask] -= GENERIC_PENALTY
        for g in np.flatnonzero(self.generic_mask):
            why[g].append("generic")
        words = _words(query)
        held = held_phrases(query)
        for i, tw in enumerate(self._words):
            if any(_contains(h, tw) for h in held):
                s[i] -= HELD_PENALTY
                why[i].append("held by the user")
            elif _contains(words, tw):
                s[i] += MENTION_BONUS
                why[i].append("named in the request")
        return s, why

    def rank(self, query: str, k: int = 5) -> list[dict]:
        """The ``k`` best tags: ``{"tag", "score", "why"}``, best first."""
        if not self.tags:
            return []
        s, why = self.scores(str(query))
        order = np.argsort(-s, kind="stable")[: max(1, int(k))]
        return [{"tag": self.tags[i], "score": round(float(s[i]), 4), "why": why[i]} for i in order]


def plain_rank(resolver: TagResolver, query: str, k: int = 5) -> list[dict]:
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


def answer(tools, query: str, k: int = 5, ranking: Sequence[dict] | None = None) -> dict:
    """Rank, localize the best tag that has a region, set the goal. Returns the parts of the
    ``ask`` dict: answer, suggested_tags, goal, path, tool_calls, ranking."""
    ranking = list(ranking) if ranking is not None else baseline_for(tools).rank(query, k)
    n_calls = 0
    chosen = None
    for cand in ranking:
        loc = tools.call("localize_tag", {"tag": cand["tag"]})
        n_calls += 1
        if loc.get("found") and loc.get("proposals"):
            chosen = (cand, loc)
            break
    suggested = [r["tag"] for r in ranking[:3]]
    if chosen is None:
        names = ", ".join(suggested) or "none"
        return {
            "answer": (
                f"Offline baseline (no LLM): no tag of the map with a region fits {query!r}; nearest tags: {names}."
            ),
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
    return {
        "answer": text,
        "suggested_tags": [cand["tag"]] + others,
        "goal": goal.get("goal") if goal.get("found") else None,
        "path": goal.get("path") if goal.get("found") else None,
        "tool_calls": n_calls,
        "ranking": ranking,
    }
