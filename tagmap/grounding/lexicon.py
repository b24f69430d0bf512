"""The words a request may use and the tags they reach: ``data/tag_lexicon.tsv``, generated from
WordNet 3.0 by ``data/make_tag_knowledge.py`` beside the tag knowledge (nothing reads WordNet at
run time).

Every WordNet noun with a concrete sense (a thing, room, place, food, plant, animal, substance,
body part) and every verb that WordNet derives a tag's noun from or to is a line; each of its
senses (most frequent first) has a kind, a gloss, and the tags of the vocabulary it reaches, with
the relation: the tag's own sense (``synonym``), a kind of it, its parent, the head of its
compound name (``head``: ``machine`` of the coffee machine), a part of it, the whole it is a part
of, or a verb of its use; ``alt`` when the sense is another sense of the tag's name
(``bathroom`` is also WordNet's toilet room) rather than the one the sense rule gave the tag.

The file is sorted by its first column and read by bisection: a request looks up a few dozen
phrases, never the whole table (no parsing at start-up).

``Lexicon.find(tokens)`` lists the phrases of a request that are WordNet words (``Phrase``), with
WordNet's inflections undone (``shelves`` -> ``shelf``, ``ironing`` -> ``iron``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tagmap.resources import data_dir

LEXICON_FILE = data_dir() / "tag_lexicon.tsv"
RELATIONS = ("synonym", "kind", "parent", "head", "part", "whole", "use")
MAX_WORDS = 4  # the longest phrase looked up
# WordNet's detachment rules (morphy): the endings of inflected forms and what replaces them
_NOUN_RULES: tuple[tuple[str, str], ...] = (("ses", "s"), ("xes", "x"), ("zes", "z"), ("ches", "ch"), ("shes", "sh"))
_NOUN_RULES += (("men", "man"), ("ies", "y"), ("s", ""))
_VERB_RULES = (("ies", "y"), ("es", "e"), ("es", ""), ("ed", "e"), ("ed", ""), ("ing", "e"), ("ing", ""), ("s", ""))


@dataclass(frozen=True)
class Sense:
    """One WordNet sense: its key, part of speech (``n``/``v``), kind (room, thing, place, pet,
    animal, food, plant, person, other; ``act`` for a verb), first lemma, gloss, and the tags it
    reaches as ``(tag, relation, depth, alt)``."""

    key: str
    pos: str
    kind: str
    lemma: str
    gloss: str
    reaches: tuple[tuple[str, str, int, bool], ...]

    @property
    def text(self) -> str:
        """What it is, as a text to compare by meaning (``lemma: gloss``)."""
        return f"{self.lemma}: {self.gloss}" if self.gloss else self.lemma


@dataclass(frozen=True)
class Phrase:
    """A run of request tokens ``[start, end)`` that is a WordNet word (``lemma``), with its noun
    and verb senses; ``verb`` is True when the word is also a verb (whether or not its verb senses
    reach a tag)."""

    start: int
    end: int
    lemma: str
    nouns: tuple[Sense, ...]
    verbs: tuple[Sense, ...]
    verb: bool
    first_kind: str = ""  # the kind of the word's most frequent noun sense (concrete or not)


class Lexicon:
    """The lexicon file, looked up by bisection (``senses``, ``find``)."""

    def __init__(self, path: str | Path = LEXICON_FILE) -> None:
        p = Path(path)
        self.path = p
        self.data = p.read_bytes() if p.is_file() else b""
        start = 0
        while self.data.startswith(b"#", start):  # the header's comment lines
            start = self.data.find(b"\n", start) + 1 or len(self.data)
        self._start = start
        self._senses: dict[str, Sense | None] = {}
        self._words: dict[str, tuple[list[str], list[str], bool, str] | None] = {}

    def __bool__(self) -> bool:
        return self._start < len(self.data)

    def _line(self, key: str) -> list[str] | None:
        """The columns of the line whose first column is ``key`` (bisection over the sorted file)."""
        k = key.encode("utf-8")
        data, lo, hi = self.data, self._start, len(self.data)
        while lo < hi:
            mid = (lo + hi) // 2
            ls = data.rfind(b"\n", lo, mid) + 1 or lo
            le = data.find(b"\n", ls)
            le = len(data) if le < 0 else le
            tab = data.find(b"\t", ls, le)
            if (data[ls:tab] if tab >= 0 else data[ls:le]) < k:
                lo = le + 1
            else:
                hi = ls
        if lo >= len(data):
            return None
        le = data.find(b"\n", lo)
        cols = data[lo : len(data) if le < 0 else le].decode("utf-8").split("\t")
        return cols if cols[0] == key else None

    def sense(self, key: str) -> Sense | None:
        if key not in self._senses:
            cols = self._line(key)
            s = None
            if cols is not None and len(cols) >= 5:
                reaches = []
                for item in cols[3].split("|") if cols[3] else ():
                    alt = item.endswith(":alt")
                    tag, rel, depth = (item[:-4] if alt else item).rsplit(":", 2)
                    reaches.append((tag, rel, int(depth), alt))
                s = Sense(key, key[1], cols[1], cols[2], cols[4], tuple(reaches))
            self._senses[key] = s
        return self._senses[key]

    def word(self, lemma: str) -> tuple[list[str], list[str], bool, str] | None:
        """(noun sense keys, verb sense keys, is a verb, kind of its first noun sense) of a lemma,
        or None."""
        if lemma not in self._words:
            cols = self._line(lemma) if lemma and not lemma.startswith("@") else None
            out = None
            if cols is not None and len(cols) >= 3:
                nouns = [k for k in cols[1].split(",") if k]
                verbs = [k for k in cols[2].split(",") if k.startswith("@")]
                out = (nouns, verbs, bool(cols[2]), cols[3] if len(cols) > 3 else "")
            self._words[lemma] = out
        return self._words[lemma]

    def lookup(self, phrase: str) -> tuple[str, tuple[Sense, ...], tuple[Sense, ...], bool, str] | None:
        """(lemma, noun senses, verb senses, is a verb, kind of its first noun sense) of a phrase,
        its inflections undone: the
        phrase itself, else its last word made a noun's base form, else (one word) a verb's."""
        words = phrase.split(" ")
        last = words[-1]
        cands = [(phrase, "nv")]
        cands += [(" ".join(words[:-1] + [last[: -len(e)] + r]), "n") for e, r in _NOUN_RULES if last.endswith(e)]
        if len(words) == 1:
            cands += [(last[: -len(e)] + r, "v") for e, r in _VERB_RULES if last.endswith(e)]
        for lemma, pos in cands:
            if len(lemma) < 2:
                continue
            w = self.word(lemma)
            if w is None:
                continue
            nouns = tuple(s for k in w[0] if "n" in pos and (s := self.sense(k)) is not None)
            verbs = tuple(s for k in w[1] if "v" in pos and (s := self.sense(k)) is not None)
            if nouns or verbs:
                return lemma, nouns, verbs, w[2] and "v" in pos, w[3]
        return None

    def find(self, tokens: list[str], skip: frozenset[str] = frozenset()) -> list[Phrase]:
        """Every run of ``tokens`` (up to ``MAX_WORDS``) that is a WordNet word; one-word runs in
        ``skip`` (function words: ``can`` is a toilet in WordNet) are left out."""
        out = []
        for a in range(len(tokens)):
            for b in range(a + 1, min(len(tokens), a + MAX_WORDS) + 1):
                if b - a == 1 and (tokens[a] in skip or len(tokens[a]) < 2):
                    continue
                got = self.lookup(" ".join(tokens[a:b]))
                if got is not None:
                    out.append(Phrase(a, b, *got))
        return out


_SHARED: Lexicon | None = None


def shared_lexicon() -> Lexicon:
    """The shipped lexicon, opened once per process."""
    global _SHARED
    if _SHARED is None:
        _SHARED = Lexicon()
    return _SHARED
