"""Writes data/tag_knowledge.tsv: what every tag a map can hold is, from WordNet 3.0.

Run from the repository root after installing Debian's WordNet database (only to regenerate
the table; nothing reads WordNet at run time):

    apt-get install wordnet-base
    .venv/bin/python data/make_tag_knowledge.py [/usr/share/wordnet]

Vocabulary: RAM's 4585 tags (data/ram/ram_tag_list.txt), the default tagger's names (the tags
of data/imagenet_to_tag.tsv) and both columns of data/class_tags/*.tsv (dataset labels such as
ScanNet's ``refridgerator`` and the tags they map to). No request or query file is read.

One row per name, from the one WordNet noun sense the sense rule picks (verbs and adjectives
when the name has no noun sense):

- the name is looked up as a WordNet lemma (spaces as ``_``, WordNet's noun exceptions and
  plural endings undone);
- sense rule: tag maps are of homes and buildings. WordNet orders a name's senses by how often
  they were tagged in text; the first concrete one (lexicographer file artifact, food, plant,
  animal, natural object, body, substance or location: ``CONCRETE``) is taken when it is a pet,
  a plant or food (``LIVING``), or a household thing; otherwise the first sense of a thing found
  in a home wins: one with a word of ``HOME`` among its hypernyms or its own lemmas, in tiers:
  household things (furnishing, appliance, fixture, tableware, utensil, container, clothing,
  linen, food, plant life, decoration, protective covering, framework, movable barrier, device,
  electronic equipment), then rooms; else the first sense of the most concrete kind, in the
  order of ``CONCRETE``, then any other. So ``microwave`` is the oven, not the wave; ``table``
  the furniture, not the data; ``iron`` the smoothing iron, not the metal or the golf club;
  ``plant`` the organism, not the factory; ``closet`` the wardrobe, not the water closet;
  ``study`` the room. Rooms are artifacts under ``room`` in WordNet (``kitchen``: a room
  equipped for preparing meals), so room names come out as places through the same rule;
- a lemma is listed as a synonym, kind, parent or part only when the sense rule, applied to that
  lemma alone, gives the same sense (``machine`` is a lemma of the car, but means a machine);
- a name that is no lemma but ends in one (``kitchen counter``, ``tv cabinet``, RAM's
  ``dinning table``) is a compound: a kind of its head (the longest WordNet lemma that ends it),
  the head's sense chosen as above among the senses whose gloss mentions the modifier when there
  are any (``computer monitor``: the display, not the supervisor);
- a dataset label with neither (ScanNet's ``refridgerator``) gets the row of the tag the class
  tables map it to (``source`` ``class:fridge``); any other name gets no row, and at run time it
  borrows the row of the known name it ends with, if any.

Columns (``|`` between several values, spaces in lemmas):
  tag, source (wordnet | compound | class:<tag>), sense (lemma.pos.NN of WordNet's first lemma of the synset),
  lexname, synonyms (the synset's other lemmas), kinds (lemmas of its hyponyms two levels down,
  at most 40), parents (lemmas of its direct hypernyms, but not of broad ones with more than 100
  descendants such as room, machine or furniture; a compound's parent is its head), parts
  (lemmas of its part meronyms and theirs, at most 24: bed -> mattress, bedstead, headboard),
  part_of (lemmas of its part holonyms), uses (``verb: gloss`` of the verbs WordNet derives the
  noun from or to, e.g. toaster -> toast: make brown and crisp by heating), gloss (the
  definition, without WordNet's quoted examples).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

# WordNet's lexicographer files, in file-number order (lexnames(5WN))
_LEXNAMES_TEXT = """
adj.all adj.pert adv.all noun.Tops noun.act noun.animal noun.artifact noun.attribute noun.body noun.cognition
noun.communication noun.event noun.feeling noun.food noun.group noun.location noun.motive noun.object noun.person
noun.phenomenon noun.plant noun.possession noun.process noun.quantity noun.relation noun.shape noun.state
noun.substance noun.time verb.body verb.change verb.cognition verb.communication verb.competition
verb.consumption verb.contact verb.creation verb.emotion verb.motion verb.perception verb.possession verb.social
verb.stative verb.weather adj.ppl
"""
LEXNAMES = tuple(_LEXNAMES_TEXT.split())
CONCRETE = (
    "noun.artifact",
    "noun.food",
    "noun.plant",
    "noun.animal",
    "noun.object",
    "noun.body",
    "noun.substance",
    "noun.location",
)
# What a home holds, in tiers: the sense rule prefers a sense whose hypernyms (or own lemmas)
# name something of the earliest tier: household things first, then rooms (a closet is the
# furniture before the water closet).
HOME = (
    (
        "furnishing",
        "appliance",
        "fixture",
        "tableware",
        "utensil",
        "container",
        "clothing",
        "linen",
        "food",
        "foodstuff",
        "plant life",
        "decoration",
        "protective covering",
        "framework",
        "movable barrier",
        "device",
        "electronic equipment",
        "cleaning implement",
    ),
    ("room",),
)
MAX_KINDS = 40
MAX_PARTS = 24
# a parent with more descendants than this (room, machine, furniture, container, device, plant)
# names too many things to say which one a request means: it is left out of ``parents``
BROAD_DESCENDANTS = 100
POS_FILES = {"n": "noun", "v": "verb", "a": "adj", "r": "adv"}
REPO = Path(__file__).resolve().parents[1]


class WordNet:
    """The parts of a WordNet 3.0 database folder (data.*, index.*, *.exc) this table needs."""

    def __init__(self, folder: str | Path) -> None:
        self.dir = Path(folder)
        self.index: dict[tuple[str, str], list[int]] = {}
        self.synsets: dict[tuple[str, int], dict] = {}
        self.exc: dict[str, list[str]] = {}
        for pos, name in POS_FILES.items():
            for line in (self.dir / f"index.{name}").read_text(encoding="latin-1").splitlines():
                if line.startswith(" "):
                    continue
                f = line.split()
                n_synsets, n_ptr = int(f[2]), int(f[3])
                offsets = [int(o) for o in f[6 + n_ptr : 6 + n_ptr + n_synsets]]
                self.index[(f[0], pos)] = offsets
        for line in (self.dir / "noun.exc").read_text(encoding="latin-1").splitlines():
            f = line.split()
            if len(f) >= 2:
                self.exc[f[0]] = f[1:]
        self._data = {pos: (self.dir / f"data.{name}").read_bytes() for pos, name in POS_FILES.items()}

    def synset(self, pos: str, offset: int) -> dict:
        key = (pos, offset)
        if key not in self.synsets:
            data = self._data[pos]
            end = data.index(b"\n", offset)
            line = data[offset:end].decode("latin-1")
            head, _, gloss = line.partition(" | ")
            f = head.split()
            lexname = LEXNAMES[int(f[1])]
            n_words = int(f[3], 16)
            words = [f[4 + 2 * i] for i in range(n_words)]
            i = 4 + 2 * n_words
            n_ptr = int(f[i])
            ptrs = []
            for k in range(n_ptr):
                sym, off, ppos, st = f[i + 1 + 4 * k : i + 5 + 4 * k]
                ptrs.append((sym, "a" if ppos == "s" else ppos, int(off), st))
            self.synsets[key] = {
                "pos": pos,
                "offset": offset,
                "lexname": lexname,
                "words": [re.sub(r"\(.*\)$", "", w).replace("_", " ") for w in words],
                "ptrs": ptrs,
                "gloss": gloss.strip(),
            }
        return self.synsets[key]

    def senses(self, lemma: str, pos: str = "n") -> list[dict]:
        return [self.synset(pos, o) for o in self.index.get((lemma, pos), [])]

    def base_forms(self, word: str) -> list[str]:
        """WordNet's noun lemma of ``word`` (its exception list, then plural endings undone)."""
        w = word.lower().replace(" ", "_")
        out = [w] if (w, "n") in self.index else []
        out += [e for e in self.exc.get(w, []) if (e, "n") in self.index]
        for suffix, repl in (("ses", "s"), ("xes", "x"), ("zes", "z"), ("ches", "ch"), ("shes", "sh"), ("ies", "y")):
            if w.endswith(suffix) and (w[: -len(suffix)] + repl, "n") in self.index:
                out.append(w[: -len(suffix)] + repl)
        if w.endswith("s") and (w[:-1], "n") in self.index:
            out.append(w[:-1])
        return list(dict.fromkeys(out))

    def related(self, s: dict, symbols: tuple[str, ...]) -> list[dict]:
        return [self.synset(p, o) for sym, p, o, _st in s["ptrs"] if sym in symbols]

    def closure(self, s: dict, symbols: tuple[str, ...], depth: int, limit: int = 100_000) -> list[dict]:
        """Synsets reachable from ``s`` over ``symbols`` within ``depth`` steps, nearest first
        (at most ``limit``)."""
        out: list[dict] = []
        seen = {s["offset"]}
        frontier = [s]
        for _ in range(depth):
            nxt = []
            for f in frontier:
                for r in self.related(f, symbols):
                    if r["offset"] not in seen:
                        seen.add(r["offset"])
                        nxt.append(r)
                        out.append(r)
                        if len(out) >= limit:
                            return out
            frontier = nxt
        return out

    def derived_verbs(self, s: dict) -> list[tuple[str, dict]]:
        """(lemma, verb synset) of the verbs a noun sense is derivationally related to (the
        lemma the pointer names: toaster -> toast)."""
        out = []
        for sym, p, o, st in s["ptrs"]:
            if sym == "+" and p == "v":
                v = self.synset(p, o)
                target = int(st[2:], 16)
                lemma = v["words"][target - 1] if 0 < target <= len(v["words"]) else v["words"][0]
                out.append((lemma.lower(), v))
        return out

    def name(self, s: dict) -> str:
        """``lemma.pos.NN`` of the synset's first lemma (NN = that lemma's sense number)."""
        lemma = s["words"][0].replace(" ", "_").lower()
        offsets = self.index.get((lemma, s["pos"]), [])
        n = offsets.index(s["offset"]) + 1 if s["offset"] in offsets else 0
        return f"{lemma}.{s['pos']}.{n:02d}"


def definition(gloss: str) -> str:
    """The gloss without WordNet's quoted examples ("...; \"an example\"")."""
    parts = [p.strip() for p in gloss.split(";")]
    keep = [p for p in parts if p and not p.startswith('"')]
    return "; ".join(keep).strip()


_ANCESTORS: dict[tuple[str, int], set[str]] = {}
_PICKED: dict[str, dict | None] = {}


def ancestors(wn: WordNet, s: dict, depth: int = 16) -> set[str]:
    """Every lemma of every hypernym of ``s`` (all paths, up to ``depth`` levels)."""
    key = (s["pos"], s["offset"])
    if key in _ANCESTORS:
        return _ANCESTORS[key]
    out: set[str] = set()
    _ANCESTORS[key] = out
    frontier = [s]
    for _ in range(depth):
        frontier = [h for f in frontier for h in wn.related(f, ("@", "@i"))]
        if not frontier:
            break
        for h in frontier:
            out.update(w.lower() for w in h["words"])
    return out


LIVING = ("noun.animal", "noun.plant", "noun.food")  # pets, plants and food belong in a home as they are


def pick(wn: WordNet, senses: list[dict], prefer: str = "") -> dict | None:
    """The sense rule (module docstring). ``prefer`` (a compound's modifier) first narrows the
    senses to those whose gloss mentions it."""
    if not senses:
        return None
    if prefer:
        words = set(re.findall(r"[a-z]+", prefer.lower()))
        hits = [s for s in senses if words & set(re.findall(r"[a-z]+", s["gloss"].lower()))]
        if hits:
            senses = hits

    def home_rank(s: dict) -> int:
        names = ancestors(wn, s) | {w.lower() for w in s["words"]}
        return min((i for i, tier in enumerate(HOME) if names.intersection(tier)), default=len(HOME))

    concrete = [s for s in senses if s["lexname"] in CONCRETE]
    first = concrete[0] if concrete else None
    if first is not None and (first["lexname"] in LIVING or home_rank(first) == 0):
        return first  # the most frequent concrete sense is already a thing of a home
    best = min(home_rank(s) for s in senses)
    if best < len(HOME):
        return next(s for s in senses if home_rank(s) == best)
    rank = {name: i for i, name in enumerate(CONCRETE)}
    return min(senses, key=lambda s: rank.get(s["lexname"], len(CONCRETE)))


def meaning(wn: WordNet, word: str) -> dict | None:
    """The noun sense the sense rule gives ``word`` on its own (memoised)."""
    w = word.lower()
    if w not in _PICKED:
        _PICKED[w] = next((m for b in wn.base_forms(w) if (m := pick(wn, wn.senses(b))) is not None), None)
    return _PICKED[w]


def lemmas(wn: WordNet, synsets: list[dict], skip: set[str], meant: bool = True) -> list[str]:
    """The lemmas of ``synsets``; with ``meant``, only those that mean them: a lemma whose own
    meaning under the sense rule is another thing is left out (``machine`` is a car in WordNet,
    but means a machine)."""
    out: list[str] = []
    for s in synsets:
        for w in s["words"]:
            w = w.lower()
            if w in skip or w in out:
                continue
            m = meaning(wn, w) if meant else None
            if m is None or m["offset"] == s["offset"]:
                out.append(w)
    return out


def kind_of(wn: WordNet, s: dict) -> str:
    """What sort of thing a sense is: room, pet (a domestic animal), animal (a vertebrate), thing
    (an artifact), place (a location), food, plant, person or other."""
    names = ancestors(wn, s) | {w.lower() for w in s["words"]}
    if "room" in names:
        return "room"
    if "domestic animal" in names:
        return "pet"
    if "vertebrate" in names:
        return "animal"  # not an egg, a nit or a cell
    return {
        "noun.artifact": "thing",
        "noun.location": "place",
        "noun.food": "food",
        "noun.plant": "plant",
        "noun.person": "person",
    }.get(s["lexname"], "plant" if "plant life" in names else "other")


def row(wn: WordNet, tag: str) -> dict | None:
    """The knowledge row of one name, or None."""
    name = " ".join(tag.lower().replace("_", " ").split())
    source, modifier, s = "wordnet", "", None
    for base in wn.base_forms(name):
        s = pick(wn, wn.senses(base))
        if s is not None:
            break
    if s is None:
        for pos in ("v", "a"):
            s = pick(wn, wn.senses(name.replace(" ", "_"), pos))
            if s is not None:
                break
    if s is None:
        words = name.split()
        for k in range(1, len(words)):
            head = " ".join(words[k:])
            for base in wn.base_forms(head):
                s = pick(wn, wn.senses(base), prefer=" ".join(words[:k]))
                if s is not None:
                    source, modifier = "compound", " ".join(words[:k])
                    break
            if s is not None:
                break
    if s is None:
        return None
    own = {name}
    hyper = wn.related(s, ("@", "@i"))
    if source == "compound":
        synonyms, kinds, parents = [], [], lemmas(wn, [s], own)
        gloss = f"a {s['words'][0].lower()} of the {modifier}: {definition(s['gloss'])}"
    else:
        synonyms = lemmas(wn, [s], own)
        kinds = lemmas(wn, wn.closure(s, ("~", "~i"), 2, MAX_KINDS), own)
        parents = lemmas(
            wn,
            [h for h in hyper if len(wn.closure(h, ("~", "~i"), 32, BROAD_DESCENDANTS + 1)) <= BROAD_DESCENDANTS],
            own,
        )
        gloss = definition(s["gloss"])
    if source == "compound" and len(wn.closure(s, ("~", "~i"), 32, BROAD_DESCENDANTS + 1)) > BROAD_DESCENDANTS:
        parents = []
    parts_of_it = lemmas(wn, wn.closure(s, ("%p",), 2, MAX_PARTS), own)
    uses = []
    if s["pos"] == "n" and source != "compound":
        for lemma, v in wn.derived_verbs(s):
            text = f"{lemma}: {definition(v['gloss'])}"
            if text not in uses:
                uses.append(text)
    terms = [name] + synonyms + kinds + parents + parts_of_it
    verbs = [t for t in dict.fromkeys(terms) if " " not in t and (t.replace("-", "_"), "v") in wn.index]
    return {
        "tag": name,
        "source": source,
        "sense": wn.name(s),
        "lexname": s["lexname"],
        "kind": kind_of(wn, s),
        "synonyms": synonyms,
        "kinds": kinds,
        "parents": parents,
        "parts": parts_of_it,
        "part_of": lemmas(wn, wn.related(s, ("#p",)), own, meant=False),
        "uses": uses[:4],
        "verbs": verbs,
        "gloss": gloss,
        "_synset": s,  # for the lexicon (not a column)
    }


# --- the lexicon: every WordNet word a request may use, and the tags it reaches ----------------------
# A request word reaches a tag when one of the word's concrete senses is the tag's sense (or
# another concrete sense of the tag's name of the same kind, room or thing: weaker, "alt"), a kind
# of it (hyponyms down to KIND_DEPTH levels, for tag senses with at most KIND_BROAD descendants),
# its parent (hypernyms up to PARENT_DEPTH levels that are not broad), the head of its compound
# name (a coffee machine is a machine), a part of it (its part meronyms two levels down and their
# kinds: a water closet is a kind of toilet, a part of the bathroom), the whole it is a part of
# (its part holonyms), or, for a verb, a verb WordNet derives the tag's noun from or to (all
# lemmas of that verb's synset: hoover and vacuum).
KIND_DEPTH = 3
KIND_BROAD = 60
PARENT_DEPTH = 2
PART_KIND_DEPTH = 1
LEX_RELATIONS = ("synonym", "kind", "parent", "head", "part", "whole", "use")
LEXICON_GLOSS_CHARS = 160


_DESCENDANTS: dict[tuple[str, int], int] = {}


def descendants(wn: WordNet, s: dict, limit: int) -> int:
    """How many hyponyms ``s`` has at any depth (counted up to ``limit + 1``)."""
    key = (s["pos"], s["offset"])
    if key not in _DESCENDANTS:
        _DESCENDANTS[key] = len(wn.closure(s, ("~", "~i"), 32, limit + 1))
    return _DESCENDANTS[key]


def _sense_key(s: dict) -> str:
    return f"@{s['pos']}{s['offset']:08d}"


def tag_relations(wn: WordNet, rows: list[dict]) -> dict[str, dict[str, tuple]]:
    """``{synset key: {tag: (relation index, depth, alt)}}``: which tags each WordNet sense reaches
    (the strongest relation per tag: not alt first, then the relation's order, then the depth)."""
    out: dict[str, dict[str, tuple]] = {}

    def add(s: dict, tag: str, rel: str, depth: int, alt: bool) -> None:
        cand = (LEX_RELATIONS.index(rel), depth, alt)
        d = out.setdefault(_sense_key(s), {})
        old = d.get(tag)
        if old is None or (cand[2], cand[0], cand[1]) < (old[2], old[0], old[1]):
            d[tag] = cand

    for r in rows:
        s0 = r.get("_synset")
        if s0 is None or s0["pos"] != "n":
            continue
        tag, compound = r["tag"], r["source"] == "compound"
        senses = [(s0, False)]
        if r["source"] == "wordnet":
            for base in wn.base_forms(tag)[:1]:
                senses += [
                    (t, True)
                    for t in wn.senses(base)
                    if t["offset"] != s0["offset"] and t["lexname"] in CONCRETE and kind_of(wn, t) == kind_of(wn, s0)
                ]
        if compound:  # a kind of its head: the head names it ("head"); the head's parts are its parts
            add(s0, tag, "head", 1, False)
            if descendants(wn, s0, KIND_BROAD) <= KIND_BROAD:
                for p in wn.related(s0, ("%p",)):
                    add(p, tag, "part", 1, False)
            continue
        for s, alt in senses:
            add(s, tag, "synonym", 0, alt)
            if descendants(wn, s, KIND_BROAD) > KIND_BROAD:
                continue  # room, furniture, device: too broad to say which thing a kind of them means
            frontier = [s]
            for depth in range(1, KIND_DEPTH + 1):
                frontier = [k for f in frontier for k in wn.related(f, ("~", "~i"))]
                for k in frontier:
                    add(k, tag, "kind", depth, alt)
            if alt:
                continue  # another sense of the tag's name: only what it is and its kinds
            frontier = [s]
            for depth in range(1, PARENT_DEPTH + 1):
                frontier = [h for f in frontier for h in wn.related(f, ("@", "@i"))]
                frontier = [h for h in frontier if descendants(wn, h, BROAD_DESCENDANTS) <= BROAD_DESCENDANTS]
                for h in frontier:
                    add(h, tag, "parent", depth, alt)
            for p in wn.related(s, ("%p",)):
                for d, q in [(1, p)] + [(2, q) for q in wn.related(p, ("%p",))]:
                    add(q, tag, "part", d, alt)
                    for k in wn.closure(q, ("~", "~i"), PART_KIND_DEPTH, 200):
                        add(k, tag, "part", d, alt)  # a kind of a part is as much a part
            for w in wn.related(s, ("#p",)):
                add(w, tag, "whole", 1, alt)
            for _lemma, v in wn.derived_verbs(s):
                add(v, tag, "use", 0, alt)
    return out


def _proper(s: dict, lemma: str) -> bool:
    """True when ``lemma`` is written with a capital in ``s`` (a proper name: Davenport, Iowa)."""
    for w in s["words"]:
        if w.lower().replace(" ", "_") == lemma or w.lower() == lemma.replace("_", " "):
            return w[:1].isupper()
    return False


def lexicon_lines(wn: WordNet, rows: list[dict]) -> list[str]:
    """The lines of data/tag_lexicon.tsv, sorted by their first column (module docstring)."""
    rel = tag_relations(wn, rows)
    senses: dict[str, dict] = {}
    words: dict[str, dict[str, list[str]]] = {}
    verbs_only: set[str] = set()
    first_kind: dict[str, str] = {}
    for (lemma, pos), offsets in wn.index.items():
        if pos not in ("n", "v"):
            continue
        keep = []
        for o in offsets:
            s = wn.synset(pos, o)
            key = _sense_key(s)
            if pos == "v":
                if key in rel:
                    keep.append(key)
                    senses[key] = s
                continue
            if s["lexname"] not in CONCRETE or _proper(s, lemma):
                continue
            kind = kind_of(wn, s)
            if key not in rel and kind in ("plant", "other") and s["lexname"] in ("noun.plant", "noun.animal"):
                continue  # a species that reaches no tag: nothing a request for a home needs
            keep.append(key)
            senses[key] = s
        if keep:
            words.setdefault(lemma.replace("_", " "), {})[pos] = keep
            if pos == "n":  # what the word mostly means (its first sense, concrete or not)
                first_kind[lemma.replace("_", " ")] = kind_of(wn, wn.synset("n", offsets[0]))
        elif pos == "v":
            verbs_only.add(lemma.replace("_", " "))  # a verb that reaches no tag (a noun after it is read as such)
    for line in (wn.dir / "noun.exc").read_text(encoding="latin-1").splitlines() + (wn.dir / "verb.exc").read_text(
        encoding="latin-1"
    ).splitlines():
        f = line.split()
        for base in f[1:]:
            for p in ("n", "v"):
                got = words.get(base.replace("_", " "), {}).get(p)
                inflected = f[0].replace("_", " ")
                if got and p not in words.get(inflected, {}):
                    words.setdefault(inflected, {})[p] = got
                    if p == "n":
                        first_kind.setdefault(inflected, first_kind.get(base.replace("_", " "), ""))
    lines = []
    for lemma, by_pos in words.items():
        if "\t" in lemma or lemma.startswith("@"):
            continue
        verb = ",".join(by_pos.get("v", [])) or ("v" if lemma in verbs_only else "")
        lines.append(f"{lemma}\t{','.join(by_pos.get('n', []))}\t{verb}\t{first_kind.get(lemma, '')}")
    for key, s in senses.items():
        reached = rel.get(key, {})
        rels = "|".join(
            f"{t}:{LEX_RELATIONS[r]}:{d}{':alt' if alt else ''}"
            for t, (r, d, alt) in sorted(reached.items(), key=lambda kv: (kv[1][2], kv[1][0], kv[1][1], kv[0]))
        )
        kind = kind_of(wn, s) if s["pos"] == "n" else "act"
        gloss = clean(definition(s["gloss"]))[:LEXICON_GLOSS_CHARS]
        lines.append(f"{key}\t{kind}\t{clean(s['words'][0].lower())}\t{rels}\t{gloss}")
    lines.sort(key=lambda line: line.split("\t", 1)[0].encode("utf-8"))
    return lines


def vocabulary() -> list[str]:
    """RAM's tags, then the default tagger's names, then the dataset class tables' names."""
    data = REPO / "data"
    names = (data / "ram" / "ram_tag_list.txt").read_text(encoding="utf-8").splitlines()
    for line in (data / "imagenet_to_tag.tsv").read_text(encoding="utf-8").splitlines()[3:]:
        cols = line.split("\t")
        if len(cols) > 2:
            names += [t for t in cols[2].split("|") if t]
    for label, tags in class_pairs():
        names += [label, *tags]
    out: list[str] = []
    seen: set[str] = set()
    for n in names:
        key = " ".join(n.lower().replace("_", " ").split())
        if key and key not in seen:
            seen.add(key)
            out.append(key)
    return out


def class_pairs() -> list[tuple[str, list[str]]]:
    """(dataset label, the tags the class tables map it to), from the ``class`` and ``tag``
    columns of data/class_tags/*.tsv (their headers name them)."""
    out: dict[str, list[str]] = {}
    for table in sorted((REPO / "data" / "class_tags").glob("*.tsv")):
        header: list[str] = []
        for line in table.read_text(encoding="utf-8").splitlines():
            cols = line.split("\t")
            if line.startswith("#") or not line.strip():
                continue
            if not header:
                header = cols
                continue
            row = dict(zip(header, cols))
            label, tag = row.get("class", ""), row.get("tag", "")
            if not label or not tag or "relabel" in (label, tag):
                continue
            key = " ".join(label.lower().replace("_", " ").split())
            out.setdefault(key, []).append(" ".join(tag.lower().split()))
    return list(out.items())


def clean(text: str) -> str:
    return " ".join(text.replace("\t", " ").split())


def main(
    folder: str = "/usr/share/wordnet",
    target: str = str(REPO / "data" / "tag_knowledge.tsv"),
    lexicon_target: str | None = None,
) -> None:
    wn = WordNet(folder)
    names = vocabulary()
    rows = [r for r in (row(wn, n) for n in names) if r is not None]
    have_rows = {r["tag"]: r for r in rows}
    for label, tags in class_pairs():  # a label WordNet lacks is the tag it maps to
        tag = next((t for t in tags if t != label and t in have_rows), None)
        if label not in have_rows and tag is not None:
            have_rows[label] = {**have_rows[tag], "tag": label, "source": f"class:{tag}", "synonyms": [tag]}
            rows.append(have_rows[label])
    ram = {" ".join(t.lower().split()) for t in (REPO / "data/ram/ram_tag_list.txt").read_text().splitlines()}
    have = {r["tag"] for r in rows}
    n_ram = sum(1 for t in ram if t in have)
    from tagmap.grounding.knowledge import COLUMNS as cols  # the columns the run time reads

    lines = [
        "# What each tag is, generated by data/make_tag_knowledge.py from WordNet 3.0 (Princeton University;",
        "# licence: data/LICENSE-wordnet.txt) for RAM's tags, the default tagger's names and the dataset class",
        "# tables. Do not edit: regenerate it, and put corrections in the overlay data/llm_tag_uses.tsv.",
        f"# {len(rows)} rows for {len(names)} names; RAM tags with a row: {n_ram} of {len(ram)}.",
        "\t".join(cols),
    ]
    for r in rows:
        lines.append("\t".join(clean("|".join(r[c])) if isinstance(r[c], list) else clean(str(r[c])) for c in cols))
    Path(target).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"{target}: {len(rows)} rows of {len(names)} names; RAM: {n_ram}/{len(ram)} ({100 * n_ram / len(ram):.1f} %)")
    lex = lexicon_lines(wn, rows)
    n_words = sum(1 for line in lex if not line.startswith("@"))
    lex_target = Path(lexicon_target) if lexicon_target else Path(target).with_name("tag_lexicon.tsv")
    header = [
        "# The words a request may use and the tags they reach, generated by data/make_tag_knowledge.py from",
        "# WordNet 3.0 (Princeton University; licence: data/LICENSE-wordnet.txt) beside data/tag_knowledge.tsv.",
        "# Do not edit: regenerate it. Lines are sorted by their first column (the run time bisects them):",
        "#   word<TAB>noun senses<TAB>verb senses<TAB>kind of its first noun sense",
        "#     (sense keys, most frequent first; v: a verb reaching no tag; the first sense may be abstract)",
        "#   @<pos><offset><TAB>kind<TAB>first lemma<TAB>tag:relation:depth[:alt]|...<TAB>gloss",
        f"# {n_words} words, {len(lex) - n_words} senses.",
    ]
    lex_target.write_text("\n".join(header + lex) + "\n", encoding="utf-8")
    print(f"{lex_target}: {n_words} words, {len(lex) - n_words} senses")


if __name__ == "__main__":
    main(*sys.argv[1:])
