"""The offline baseline (``tagmap ask --no-llm``): rank a map's tags against a request by what
they are, without an LLM; send the robot to the best one, or say that the map has nothing for it.

Score of a tag for a request q, one scale for every tag (cosines of all-MiniLM-L6-v2 embeddings;
the tag knowledge is ``tagmap.grounding.knowledge``: WordNet's gloss, uses, synonyms, kinds, parents and
parts of every tag, plus the hand-written overlay):

- ``0.85 * cos(q, text) + 0.15 * cos(q, name)``, ``text`` the best-fitting of the tag's knowledge
  texts (its gloss line, each use, each overlay clause; a tag known by nothing else than its name
  has its name as its text). A request rarely names its goal ("please heat up my lunch"); what a
  thing is and is for is closer to it than its name;
- ``+ TERM_BONUS`` when the request names the tag by a word (its name or a synonym +0.25, a kind
  of it or its parent class +0.2, one of its parts +0.15: "settee" names the couch, "mattress"
  the bed). Words are matched whole, longest first, against the map's tags and every known tag
  ("sewing machine" is one thing, not a kind of "machine"); a request word WordNet knows
  (``tagmap.grounding.lexicon``: every concrete noun and the verbs of tags' uses) reaches tags by its
  own senses instead (``LEXICON_BONUS``: synonym, kind, parent, part, whole, use), and a word that
  names where to go is also compared by its gloss with the map's rooms or things;
- ``- 0.5`` for generic tags (``data/llm_generic_tags.txt``: colours, surfaces, scene words,
  verbs such as floor, wall, white, sleep) and for tags seen from 60 % or more of the kept
  viewpoints of a map of at least 10: a tagger emits them everywhere and they are no place to go;
- ``- 0.5`` for what the user already holds: a tag named right after *my / these / this / our /
  your* ("take my phone and charge it": not the phone).

"Not here" (``decide``): the map has nothing for the request when its best tag with a region
scores below ``FOUND_THRESHOLD``, or when the request names a known thing that the map lacks
(a tag of the knowledge table, e.g. "sauna") and that thing, scored the same way, beats every
tag of the map ("play the guitar": the map's speaker is the least bad match, not a guitar).
Then the answer is ``found: false`` with the reason and the candidates, and no goal is set.

``plain_rank`` is the reference it is measured against: ``cos(q, name)`` alone.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tagmap.grounding.knowledge import RELATIONS, Knowledge, TermIndex, read_overlay, shared_knowledge, stem, words_of
from tagmap.grounding.lexicon import Lexicon, shared_lexicon
from tagmap.grounding.phrases import (
    BREAKS,
    DETERMINERS,
    FUNCTION,
    STOP,
    definite,
    goal_frame,
    held_positions,
    noun_context,
    room_context,
)
from tagmap.grounding.resolver import TagResolver, normalise
from tagmap.resources import data_dir
from tagmap.rooms import region_tag_names

DATA_DIR = data_dir()
USES_FILE = DATA_DIR / "llm_tag_uses.tsv"
GENERIC_FILE = DATA_DIR / "llm_generic_tags.txt"

USE_WEIGHT = 0.85
GENERIC_PENALTY = 0.5
HELD_PENALTY = 0.5
# what naming a tag by one of its words adds (the tag itself or a synonym, a kind of it or its
# parent class, a part of it)
TERM_BONUS = {"name": 0.25, "synonym": 0.25, "kind": 0.2, "parent": 0.2, "part": 0.15}
MENTION_BONUS = TERM_BONUS["name"]
# what a request word adds when WordNet relates one of its senses to a tag (data/tag_lexicon.tsv):
# the tag's own sense, a kind of it, its parent, a part of it, the whole it belongs to, a verb of
# its use; less per level further away, x ALT_FACTOR through another sense of the tag's name (alt)
LEXICON_BONUS = {"synonym": 0.25, "kind": 0.2, "parent": 0.2, "part": 0.15, "whole": 0.1, "use": 0.0}
DEPTH_STEP = 0.03
ALT_FACTOR = 0.8
SENSE_DECAY = 0.9
# the senses of a request word whose glosses are compared with the tags' texts
GLOSS_SENSES = 2
# a request word that reaches a tag of the map this strongly (a synonym, kind, parent or near
# part) is not asking for something the map lacks
ABSENT_BLOCK = 0.125
# a thing the request names that the map lacks is served by the map's tag of its group (rooms
# and places, or things) whose texts come this close to its gloss (cosine); else "not here"
SUBSTITUTE_THRESHOLD = 0.70
ROOMISH = frozenset(("room", "place"))
GLOSS_KINDS = frozenset(("room", "thing", "pet", "animal", "place", "plant"))
UBIQUITOUS_SHARE = 0.6
UBIQUITOUS_MIN_VIEWS = 10
# below this, no tag of the map serves the request (chosen on the project's development sets,
# docs/llm.md)
FOUND_THRESHOLD = 0.30
# a known thing the request names counts against the map only if it is of a kind one goes to
# (tag_knowledge.tsv's ``kind``; not food, plants, people or abstractions)
GOAL_KINDS = frozenset(("room", "thing", "pet", "animal", "place"))
N_CANDIDATES = 5


def read_uses(path: str | Path = USES_FILE) -> dict[str, str]:
    """The overlay of hand-written uses (``tagmap.grounding.knowledge.read_overlay``)."""
    return read_overlay(path)


def read_generic(path: str | Path = GENERIC_FILE) -> set[str]:
    return {
        normalise(line)
        for line in Path(path).read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    }


_stem = stem
_words = words_of


@dataclass
class Analysis:
    """One request against one map: a score and reasons per tag, and the known things the
    request names that the map does not have (``absent``: ``{"tag", "score", "why"}``)."""

    scores: np.ndarray
    why: list[list[str]]
    absent: list[dict] = field(default_factory=list)


def _outermost(spans: list[tuple[int, int]]) -> set[tuple[int, int]]:
    """The spans not strictly inside another one (longest match wins)."""
    return {(a, b) for a, b in spans if not any(c <= a and b <= d and (c, d) != (a, b) for c, d in spans)}


class Baseline:
    """Ranks one map's tags against requests (the tag and knowledge embeddings are computed once)."""

    def __init__(
        self,
        resolver: TagResolver,
        counts: dict[str, int] | None = None,
        n_kept: int = 0,
        uses: dict[str, str] | None = None,
        generic: set[str] | None = None,
        knowledge: Knowledge | None = None,
        lexicon: Lexicon | None = None,
    ) -> None:
        """``uses``: the overlay of hand-written uses (None: ``data/llm_tag_uses.tsv``);
        ``knowledge``: the tag knowledge (None: the shipped tables, with ``uses`` as overlay);
        ``lexicon``: the request words WordNet knows (None: ``data/tag_lexicon.tsv``; an empty
        ``Lexicon`` of a missing file: none)."""
        self.resolver = resolver
        self.tags = resolver.tags
        if knowledge is None:
            knowledge = shared_knowledge() if uses is None else Knowledge(overlay=uses)
        self.knowledge = knowledge
        self.generic = read_generic() if generic is None else generic
        counts = counts or {}
        ubiquitous = {t for t, n in counts.items() if n_kept >= UBIQUITOUS_MIN_VIEWS and n >= UBIQUITOUS_SHARE * n_kept}
        self.generic_mask = np.array([normalise(t) in self.generic or t in ubiquitous for t in self.tags], bool)
        self.entries = knowledge.entries(self.tags)
        self._text_emb: tuple[np.ndarray, np.ndarray] | None = None
        self._terms = TermIndex((i, e.terms) for i, e in enumerate(self.entries))
        # what the map has, in words: its tags, every word run of their names, and every term
        # that names one of them (a request naming any of these is not asking for something else)
        self.lexicon = shared_lexicon() if lexicon is None else lexicon
        # a name the lexicon knows -> the map's rows it is (their tag) or whose row they borrow
        self._rows_of: dict[str, list[tuple[int, bool]]] = {}
        for i, t in enumerate(self.tags):
            name = normalise(t)
            self._rows_of.setdefault(name, []).append((i, False))
            words = name.split()
            for k in range(1, len(words)):  # "bathroom sink" is a kind of sink, "home office" of office
                if " ".join(words[k:]) not in self.generic:  # not every "... room" of a "room"
                    self._rows_of.setdefault(" ".join(words[k:]), []).append((i, True))
        rooms = region_tag_names()
        self.is_room = np.array(
            [e.kind == "room" or normalise(t) in rooms for t, e in zip(self.tags, self.entries)], bool
        )
        # what the map has, in words: every word run of its tags' names (a request naming one, or
        # a term of a tag, is not asking for something else)
        self._present: set[str] = set()
        self._names = {normalise(t) for t in self.tags}
        for t in self.tags:
            w = words_of(t)
            self._present.update(" ".join(w[a:b]) for a in range(len(w)) for b in range(a + 1, len(w) + 1))

    @property
    def text_embeddings(self) -> tuple[np.ndarray, np.ndarray]:
        """(embeddings of the map's tags' knowledge texts, the tag row of each).

        The texts of the tags the tables know ship embedded (``data/tag_knowledge_emb.npz``);
        others (a user's overlay lines) are embedded on the map's first request. Cached beside the
        map's tag embeddings (``knowledge-<model>-<texts hash>.npy`` in its cache folder)."""
        if self._text_emb is None:
            texts, owner = [], []
            for i, e in enumerate(self.entries):
                texts += e.texts
                owner += [i] * len(e.texts)
            owner_a = np.asarray(owner, dtype=np.int64)
            hidden = self.resolver.model.hidden
            if not texts:
                self._text_emb = (np.zeros((0, hidden), np.float32), owner_a)
                return self._text_emb
            digest = hashlib.sha256(json.dumps(texts).encode()).hexdigest()[:16]
            d = self.resolver.cache_dir
            path = d / f"knowledge-{self.resolver.model.model_id}-{digest}.npy" if d is not None else None
            emb = None
            if path is not None and path.is_file():
                try:
                    a = np.load(path, allow_pickle=False)
                    emb = a if a.shape == (len(texts), hidden) and a.dtype == np.float32 else None
                except (OSError, ValueError):
                    emb = None
            if emb is None:  # the texts of known tags ship embedded (data/tag_knowledge_emb.npz)
                model = self.resolver.model
                emb = getattr(model, "encode_known", model.encode)(texts)
                if path is not None:
                    TagResolver._write_cache(path, emb)
            self._text_emb = (emb, owner_a)
        return self._text_emb

    def _absent_candidates(
        self,
        words: list[str],
        kept: set[tuple[int, int]],
        held: set[int],
        tokens: list[str],
        termed: frozenset[tuple[int, int]] | set[tuple[int, int]] = frozenset(),
    ) -> list[tuple[str, str]]:
        """(name, the request's words for it) of the known tags the request asks for that the map
        lacks: outermost spans, not held, after a definite article or in an existence question
        (``definite``), not modifying a following name ("the flat screen") nor measuring
        ("a pot of tea"), of a kind one goes to (``GOAL_KINDS``), and not a synonym, part or kind
        of a tag of the map (``termed``: the spans that name one of the map's tags by a term)."""
        out: list[tuple[str, str]] = []
        starts = {a for a, _b in kept}
        for name, _rel, _term, a, b in self.knowledge.find_names(words):
            if (a, b) not in kept or not self._asks_for(tokens, a, b, held, starts):
                continue
            phrase = " ".join(words[a:b])
            if phrase in self._present or (a, b) in termed or name in [n for n, _ in out]:
                continue
            if b - a == 1 and (words[a] in FUNCTION or words[a] in STOP):
                continue
            row = self.knowledge.table.get(normalise(name))
            if normalise(name) in self.generic or (row is not None and row["kind"] not in GOAL_KINDS):
                continue
            word = self.lexicon.word(phrase) if self.lexicon else None
            if word is not None and word[3] not in GOAL_KINDS:
                continue  # the request's word mostly means something else ("trash" is not chalk)
            related = (row["synonyms"] + row["parents"] + row["part_of"]) if row is not None else []
            if any(normalise(t) in self._names for t in related):
                continue  # a synonym, kind or part of a tag of the map
            out.append((name, phrase))
        return out

    def _asks_for(self, tokens: list[str], a: int, b: int, held: set[int], starts: set[int]) -> bool:
        """True when the words ``[a, b)`` ask for a thing: not held, after a definite article or
        in an existence question, not modifying a following name, not a measure ("a pot of")."""
        if held.intersection(range(a, b)) or b in starts or not definite(tokens, a):
            return False
        return not (b < len(tokens) and tokens[b] == "of")

    def _mentions(self, i: int, name: str) -> bool:
        """True when tag ``i``'s knowledge texts mention ``name`` (the bookshelf keeps books, the
        mailbox takes mail: a request for the thing is served by the tag)."""
        want = words_of(name)
        if not want:
            return False
        for text in self.entries[i].texts:
            have = words_of(text)
            for a in range(len(have) - len(want) + 1):
                if all(h.startswith(w[: max(4, len(w) - 1)]) for h, w in zip(have[a : a + len(want)], want)):
                    return True
        return False

    def _lexicon_reach(self, senses, modified: bool = False) -> dict[int, tuple[float, str]]:
        """{map row: (bonus, relation)} of the tags ``senses`` reach (the best per row; the
        ``modified`` word of a request, "the karaoke machine", does not reach the map's other
        kinds of it by their head, the coffee machine)."""
        out: dict[int, tuple[float, str]] = {}
        for rank, sense in enumerate(senses):
            for tag, rel0, depth0, alt in sense.reaches:
                for i, via_head in self._rows_of.get(tag, ()):
                    rel, depth = ("parent" if rel0 == "head" else rel0), depth0
                    if (via_head or rel0 in ("head", "parent")) and modified:
                        continue  # "the bedside table" is not the kitchen table (a kind of table)
                    if via_head:  # a tag whose name ends in this one: a kind of it
                        rel, depth = ("parent", 1) if rel == "synonym" else (rel, depth + 1)
                    elif not alt and tag in self.knowledge.replaced:
                        continue  # the overlay says WordNet's sense of this tag is not a home's
                    bonus = LEXICON_BONUS[rel] - DEPTH_STEP * max(0, depth - 1)
                    bonus *= (ALT_FACTOR if alt else 1.0) * SENSE_DECAY**rank
                    if bonus > out.get(i, (0.0, ""))[0]:
                        out[i] = (bonus, rel)
        return out

    def analyse(self, query: str) -> Analysis:
        """Scores and reasons of every tag for ``query``, and the absent things it names."""
        query = str(query)
        words = words_of(query)
        tokens = re.findall(r"[a-z][a-z'-]*", query.lower())
        bare = [t[:-2] if t.endswith("'s") else t for t in tokens]
        held = held_positions(query)
        matches = [
            m
            for m in self._terms.find(words)
            if not (m[4] - m[3] == 1 and m[2] in self.entries[m[0]].verbs and not noun_context(tokens, m[3]))
        ]
        termed = {(a, b) for *_x, a, b in matches}
        named_known = self.knowledge.find_names(words)
        phrases = self.lexicon.find(bare, BREAKS) if self.lexicon else []
        kept = _outermost(
            [(a, b) for *_x, a, b in matches]
            + [(a, b) for *_x, a, b in named_known]
            + [(p.start, p.end) for p in phrases]
        )
        starts = {a for a, _b in kept}
        # the request's WordNet words: what each reaches, the glosses to compare, the absent things
        lex_best: dict[int, tuple[float, str, str]] = {}
        lex_spans: set[tuple[int, int]] = set()
        lex_held: set[int] = set()
        glosses: list[tuple[str, bool]] = []  # (text, of a room or place)
        lex_absent: list[tuple[str, str, list]] = []
        lex_served: set[str] = set()  # the request's words (as ``words_of`` spells them) a tag of the map serves
        for ph in phrases:
            span = (ph.start, ph.end)
            if span not in kept:
                continue
            one = ph.end - ph.start == 1
            noun = bool(ph.nouns) and (not ph.verb or not one or noun_context(tokens, ph.start))
            senses = list(ph.nouns if noun else (ph.verbs if one else ()))
            if not senses:
                continue
            lex_spans.add(span)
            if noun and room_context(tokens, ph.start):  # "in the lounge": a room, not the sofa
                senses = [x for x in senses if x.kind in ROOMISH or self._reaches_room(x)] or senses
            modified = ph.start > 0 and tokens[ph.start - 1] not in BREAKS | DETERMINERS
            reach = self._lexicon_reach(senses, modified) if normalise(ph.lemma) not in self.generic else {}
            if held.intersection(range(*span)):  # "my coat": not the coat, nor a jacket (a kind of coat)
                lex_held.update(i for i, (_b, rel) in reach.items() if rel in ("synonym", "parent"))
                continue
            term = " ".join(tokens[ph.start : ph.end])
            for i, (bonus, rel) in reach.items():
                if bonus > lex_best.get(i, (0.0, "", ""))[0]:
                    lex_best[i] = (bonus, rel, term)
            if not noun:
                continue
            direct = any(rel == "synonym" and bonus >= LEXICON_BONUS["synonym"] for bonus, rel in reach.values())
            if not direct and goal_frame(tokens, ph.start) and normalise(ph.lemma) not in self.generic:
                # what the word means, when it names where to go (not the dishes one washes)
                glosses += [(x.text, x.kind in ROOMISH) for x in senses[:GLOSS_SENSES] if x.kind in GLOSS_KINDS]
            real = {i for i, (bonus, _r) in reach.items() if not self.generic_mask[i] and bonus >= ABSENT_BLOCK}
            if real:
                lex_served.add(" ".join(words[ph.start : ph.end]))
            goal = [x for x in senses if x.kind in GOAL_KINDS]
            if (
                goal
                and ph.first_kind in GOAL_KINDS
                and not real
                and self._asks_for(tokens, ph.start, ph.end, held, starts)
                and span not in termed
                and " ".join(words[ph.start : ph.end]) not in self._present
                and " ".join(words_of(ph.lemma)) not in self._present
                and normalise(ph.lemma) not in self.generic
            ):
                lex_absent.append((ph.lemma, term, goal[:GLOSS_SENSES]))
        absent = [(n, p) for n, p in self._absent_candidates(words, kept, held, tokens, termed) if p not in lex_served]
        absent_texts: list[str] = []
        absent_owner: list[int] = []
        for j, (name, _phrase) in enumerate(absent):
            texts = [name] + self.knowledge.entry(name).texts
            absent_texts += texts
            absent_owner += [j] * len(texts)
        for name, phrase, senses in lex_absent:
            if name in [n for n, _ in absent] or any(phrase == p for _n, p in absent):
                continue
            j = len(absent)
            absent.append((name, phrase))
            texts = [name] + [x.text for x in senses]
            absent_texts += texts
            absent_owner += [j] * len(texts)
        enc = self.resolver.encode([query] + [g for g, _r in glosses] + absent_texts)
        q = enc[0]
        g_emb = enc[1 : 1 + len(glosses)]
        name_cos = self.resolver.embeddings @ q
        emb, owner = self.text_embeddings
        use = self._best_text(emb, owner, q, name_cos)
        for (_text, roomish), g in zip(glosses, g_emb):
            # a word of the request, said as WordNet defines it: compared with the tags of its group
            fit = self._best_text(emb, owner, g, self.resolver.embeddings @ g)
            group = self.is_room if roomish else ~self.is_room
            use = np.where(group, np.maximum(use, fit), use)
        s = (USE_WEIGHT * use + (1 - USE_WEIGHT) * name_cos).astype(np.float64)
        why: list[list[str]] = [[] for _ in self.tags]
        s[self.generic_mask] -= GENERIC_PENALTY
        for g in np.flatnonzero(self.generic_mask):
            why[g].append("generic")
        best: dict[int, tuple[str, str]] = {}
        held_rows: set[int] = set(lex_held)
        for i, rel, term, a, b in matches:
            if (a, b) not in kept or term in self.generic or ((a, b) in lex_spans and rel != "name"):
                continue  # a WordNet word of the request: its senses decide what it names
            if held.intersection(range(a, b)):
                if rel in ("name", "synonym"):
                    held_rows.add(i)
                continue
            if i not in best or RELATIONS.index(rel) < RELATIONS.index(best[i][0]):
                best[i] = (rel, term)
        for i in held_rows:
            s[i] -= HELD_PENALTY
            why[i].append("held by the user")
        for i in set(best) | set(lex_best):
            if i in held_rows:
                continue
            term_bonus = TERM_BONUS[best[i][0]] if i in best else 0.0
            lex_bonus = lex_best[i][0] if i in lex_best else 0.0
            if term_bonus >= lex_bonus:
                rel, term = best[i]
                s[i] += term_bonus
                why[i].append("named in the request" if rel == "name" else f"the request names its {rel} {term!r}")
            else:
                _b, rel, term = lex_best[i]
                s[i] += lex_bonus
                why[i].append(f"WordNet: the request's {term!r} is its {rel}")
        out: list[dict] = []
        top = np.argsort(-s, kind="stable")[:3]
        if absent:
            a_emb = enc[1 + len(glosses) :]
            a_own = np.asarray(absent_owner)
            for j, (name, phrase) in enumerate(absent):
                if any(self._mentions(int(i), name) or self._mentions(int(i), phrase) for i in top):
                    continue  # what the map's best tags are for: not asked for elsewhere
                rows = np.flatnonzero(a_own == j)
                if self._substitute(emb, owner, a_emb[rows[1:]], name) is not None:
                    continue  # the map has its near equivalent
                cos = a_emb[rows] @ q
                score = USE_WEIGHT * float(cos.max()) + (1 - USE_WEIGHT) * float(cos[0]) + TERM_BONUS["name"]
                out.append({"tag": name, "score": round(score, 4), "why": ["named in the request", "not in this map"]})
            out.sort(key=lambda r: -r["score"])
        return Analysis(s, why, out)

    def _reaches_room(self, sense) -> bool:
        return any(self.is_room[i] for tag, *_r in sense.reaches for i, _h in self._rows_of.get(tag, ()))

    def _best_text(self, emb: np.ndarray, owner: np.ndarray, v: np.ndarray, name_cos: np.ndarray) -> np.ndarray:
        """Per tag, the cosine of ``v`` with its best-fitting knowledge text (its name's,
        ``name_cos``, for a tag known by its name alone)."""
        use = np.full(len(self.tags), -np.inf, dtype=np.float64)
        if len(owner):
            np.maximum.at(use, owner, emb @ v)
        return np.where(np.isfinite(use), use, name_cos)

    def _substitute(self, emb: np.ndarray, owner: np.ndarray, gloss_emb: np.ndarray, name: str) -> int | None:
        """The map's tag that serves as the absent thing ``name`` (its gloss embeddings
        ``gloss_emb``): the non-generic tag of its group whose texts come closest to one of them,
        when that is at least ``SUBSTITUTE_THRESHOLD``; else None."""
        if not len(gloss_emb):
            return None
        row = self.knowledge.table.get(normalise(name))
        roomish = row is not None and row["kind"] in ROOMISH
        best, best_i = -1.0, None
        for g in gloss_emb:
            fit = self._best_text(emb, owner, g, self.resolver.embeddings @ g)
            ok = ~self.generic_mask & (self.is_room if roomish else ~self.is_room)
            if ok.any():
                i = int(np.argmax(np.where(ok, fit, -np.inf)))
                if fit[i] > best:
                    best, best_i = float(fit[i]), i
        return best_i if best >= SUBSTITUTE_THRESHOLD else None

    def named_by(self, word: str) -> str | None:
        """The map's tag that ``word`` (as a whole) names through the tag knowledge: a tag whose
        synonym, kind, parent or part it is (``wardrobe`` -> ``closet``, ``mattress`` -> ``bed``);
        the strongest relation wins, then the most-seen tag. None when it names none."""
        words = words_of(word)
        if not words:
            return None
        whole = [(RELATIONS.index(rel), i) for i, rel, _t, a, b in self._terms.find(words) if (a, b) == (0, len(words))]
        if not whole:
            return None
        rank, _ = min(whole)
        rows = {i for r, i in whole if r == rank}
        # a part of a part: the nearer whole wins (a mattress is the bed's, then the bedroom's)
        nearer = {i for i in rows if not any(normalise(self.tags[j]) in self.entries[i].terms for j in rows - {i})}
        return self.tags[min(nearer or rows)]

    def scores(self, query: str) -> tuple[np.ndarray, list[list[str]]]:
        """(score per tag, reasons per tag)."""
        a = self.analyse(query)
        return a.scores, a.why

    def rank(self, query: str, k: int = N_CANDIDATES) -> list[dict]:
        """The ``k`` best tags: ``{"tag", "score", "why"}``, best first."""
        return self._ranking(self.analyse(query), k)

    def _ranking(self, a: Analysis, k: int) -> list[dict]:
        if not self.tags:
            return []
        order = np.argsort(-a.scores, kind="stable")[: max(1, int(k))]
        return [{"tag": self.tags[i], "score": round(float(a.scores[i]), 4), "why": a.why[i]} for i in order]

    def ranked(self, query: str, k: int = N_CANDIDATES) -> tuple[list[dict], list[dict]]:
        """(the ``k`` best tags, the absent things the request names, best first)."""
        a = self.analyse(query)
        return self._ranking(a, k), a.absent
