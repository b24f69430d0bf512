"""What a request's words say about where it points: the word classes (determiners, stop and
function words, prepositions of place, words of going and finding) and the tests the offline
baseline (``tagmap.grounding.baseline``) runs on a word's position: held things ("my phone"),
a noun's context, a definite mention, a goal frame ("where is ..."), a room context ("in the
lounge")."""

from __future__ import annotations

import re

from tagmap.grounding.knowledge import words_of


def wordset(text: str) -> frozenset[str]:
    return frozenset(text.split())


POSSESSIVES = wordset("my these this those our your")
# words before a noun: a word that is also a verb ("iron", "store", "check") names a thing only
# with one of these among the three words before it ("the iron", "an old store")
DETERMINERS = wordset(
    "the a an this that these those my your our his her their its some any no another each every one two three "
    "several many few more of"
)
STOP = wordset(
    "and or is are on in to for with it at from of please up down out away off into onto that which while before after"
)
# words that never name a thing by themselves, however WordNet lists them ("can" is a toilet)
FUNCTION = wordset(
    "a an the i me my you we us it can could will would should may might must do does did have has had be is am "
    "are was get go take bring put make let want need like some something thing there here where what please now "
    "just all one time way back over again"
)
BREAKS = STOP | FUNCTION
DEFINITE = wordset("the that those")
ROOM_PREPOSITIONS = wordset("in into inside within")
# words after which a request names its goal (verbs of going and finding, "to", "where")
GOAL_WORDS = wordset("to toward towards where where's find locate show see check visit reach")


def contains(seq: list[str], sub: list[str]) -> bool:
    n = len(sub)
    return n > 0 and any(seq[i : i + n] == sub for i in range(len(seq) - n + 1))


def held_positions(query: str) -> set[int]:
    """Word positions (as ``words_of`` counts them) right after my / these / this / those / our /
    your, up to three words and a stop word: what the user already holds."""
    tokens = re.findall(r"[a-z][a-z'-]*", query.lower())
    held: set[int] = set()
    for i, t in enumerate(tokens):
        if t in POSSESSIVES:
            for j in range(i + 1, min(i + 4, len(tokens))):
                if tokens[j] in STOP:
                    break
                held.add(j)
    return held


def noun_context(tokens: list[str], start: int) -> bool:
    """True when a determiner comes right before ``start``, or two words before with another
    word between (the word there is used as a noun, not a verb: "the iron", "the old iron", not
    "iron my shirt" or "my phone and charge it")."""
    for t in reversed(tokens[max(0, start - 2) : start]):
        if t in DETERMINERS:
            return True
        if t in BREAKS:
            return False
    return False


def definite(tokens: list[str], start: int) -> bool:
    """True when the word at ``start`` refers to a thing the speaker takes to be there: a definite
    article or demonstrative among the two words before it ("the guitar", "that old chair"), or
    an existence question ("is there a sauna", "do you have any ..."). An indefinite thing ("play a
    board game", "do a puzzle") is what an activity needs, not a place to go."""
    before = tokens[max(0, start - 2) : start]
    for t in reversed(before):
        if t in DEFINITE:
            return True
        if t in BREAKS and t not in DETERMINERS:
            break
    lead = tokens[max(0, start - 5) : start]
    return any(lead[i : i + 2] in (["is", "there"], ["are", "there"], ["you", "have"]) for i in range(len(lead)))


def goal_frame(tokens: list[str], start: int) -> bool:
    """True when the word at ``start`` names where to go: after a verb of going or finding or a
    preposition of place ("take me to the settee", "where is the bookcase", "find the loo", "wait
    in the lounge"), at most a determiner and one more word between, or as the request's first
    word; not the object of another verb ("wash the dishes", "cook some pasta")."""
    if room_context(tokens, start) or definite(tokens, start) and "there" in tokens[max(0, start - 4) : start]:
        return True
    for t in reversed(tokens[max(0, start - 3) : start]):
        if t in GOAL_WORDS:
            return True
        if t not in DETERMINERS:
            return start == 0
    return start == 0


def room_context(tokens: list[str], start: int) -> bool:
    """True when a preposition of place comes before the word at ``start``, at most a determiner
    and one more word between ("meet me in the lounge", "wait inside the hall")."""
    for t in reversed(tokens[max(0, start - 3) : start]):
        if t in ROOM_PREPOSITIONS:
            return True
        if t in BREAKS and t not in DETERMINERS:
            return False
    return False


def held_phrases(query: str) -> list[list[str]]:
    """The (stemmed) words after my / these / this / our / your, up to a stop word."""
    words = words_of(query)
    held = sorted(held_positions(query))
    out: list[list[str]] = []
    for p in held:
        if out and p - 1 in held:
            out[-1].append(words[p])
        else:
            out.append([words[p]])
    return out
