"""Room tags inferred per viewpoint from the objects it shows, and the region tags (issue 13, part 3).

Offline taggers (the default ImageNet tagger, the labels tagger without room labels) rarely name
rooms, yet regions matter to the LLM ("the kitchen fridge"). ``data/room_tags.tsv`` holds rules
``object_tag -> room_tag`` with a confidence: a prior, written by hand, that a view showing the
object shows (or stands in) that room; every name is a RAM tag. :func:`infer_room_tags` adds, for
every kept viewpoint, each room tag one of its tags triggers, with the highest confidence among
its triggers, as rows of source ``"inferred"``. A (room, viewpoint) pair the tagger tagged itself
keeps the tagger's row: what the tagger saw wins over a prior.

The rows are rows of ``tags.parquet`` (the ``source`` column tells them apart), so every consumer
(localization, ``tagmap tags``, the LLM tools) sees them like any tag. The pipeline runs the
inference in its export stage (``ExportOptions.room_inference``, on by default);
``tagmap.evaluation.mapping`` builds with the same options (``ExportOptions``).

``data/region_tags.txt`` lists the tags localized as regions (room-sized proposals) when
``LocalizationOptions.region_tags`` is ``"rooms"``: see :func:`region_tag_names`.
"""

from __future__ import annotations

import csv
import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.names import normalise_whitespace, tag_name
from tagmap.resources import data_dir
from tagmap.tag_map import TagMap

INFERRED = "inferred"
ROOM_RULES_NAME = "room_tags.tsv"
REGION_TAGS_NAME = "region_tags.txt"


def room_rules_file() -> Path:
    """The shipped rule table (``data/room_tags.tsv``)."""
    return data_dir() / ROOM_RULES_NAME


@dataclass(frozen=True)
class RoomRule:
    object_tag: str
    room_tag: str
    confidence: float


def read_room_rules(path: str | Path | None = None) -> list[RoomRule]:
    """The rules of a room-rule table (default ``data/room_tags.tsv``): tab-separated columns
    ``object_tag``, ``room_tag``, ``confidence`` in (0, 1] (others, such as ``basis``, are notes);
    lines starting with ``#`` are comments."""
    p = Path(path) if path is not None else room_rules_file()
    if not p.is_file():
        raise InputError(f"{p}: room rule table not found; pass a TSV with object_tag, room_tag, confidence")
    lines = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
    rules = []
    for k, row in enumerate(csv.DictReader(lines, delimiter="\t")):
        try:
            obj, room, conf = row["object_tag"].strip(), row["room_tag"].strip(), float(row["confidence"])
        except (KeyError, AttributeError, TypeError, ValueError):
            raise InputError(
                f"{p}: rule {k + 1} needs tab-separated object_tag, room_tag and a numeric confidence"
            ) from None
        if not obj or not room:
            raise InputError(f"{p}: rule {k + 1} has an empty object_tag or room_tag")
        if not 0.0 < conf <= 1.0:
            raise InputError(f"{p}: rule {k + 1} ({obj} -> {room}): confidence {conf:g} is outside (0, 1]")
        room = tag_name(room, f"{p}: rule {k + 1} room_tag", "fix the rule")  # a tag the map will publish
        rules.append(RoomRule(normalise_whitespace(obj), room, conf))
    if not rules:
        raise InputError(f"{p}: no rules (header object_tag, room_tag, confidence, then one rule per line)")
    return rules


def rules_sha256(path: str | Path | None = None) -> str:
    """sha256 of a rule table's bytes (what the export stage's hash covers)."""
    p = Path(path) if path is not None else room_rules_file()
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError:
        return f"unreadable: {p}"  # the stage reports the missing file when it runs


def room_tag_names(rules: list[RoomRule] | None = None) -> set[str]:
    """The room tags the rules can produce."""
    return {r.room_tag for r in (rules if rules is not None else read_room_rules())}


@functools.cache
def region_tag_names() -> frozenset[str]:
    """The tags localized as regions under ``region_tags="rooms"``: ``data/region_tags.txt``."""
    text = (data_dir() / REGION_TAGS_NAME).read_text(encoding="utf-8")
    return frozenset(ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#"))


def infer_room_tags(
    tm: TagMap, rules: list[RoomRule] | None = None, min_confidence: float = 0.0, kept_only: bool = True
) -> TagMap:
    """A new map with the inferred room rows added (source ``"inferred"``).

    A rule fires when its object tag is among a viewpoint's tags (kept viewpoints only, unless
    ``kept_only`` is False) and its confidence is at least ``min_confidence``; the room row gets
    the highest confidence among the rules that fire. Pairs the map already has stay as they are.
    """
    rules = rules if rules is not None else read_room_rules()
    by_object: dict[str, list[RoomRule]] = {}
    for r in rules:
        if r.confidence >= min_confidence:
            by_object.setdefault(r.object_tag, []).append(r)
    best: dict[tuple[str, int], float] = {}
    for obj, rs in by_object.items():
        if obj not in tm:
            continue
        rows = tm.observations(obj, kept_only=kept_only).rows
        for r in rs:
            for row in rows.tolist():
                key = (r.room_tag, int(row))
                best[key] = max(best.get(key, 0.0), r.confidence)
    tags, vids, conf = tm.pairs()
    existing = set(zip(tags, list(vids), strict=True))
    vid_of = tm.viewpoints.viewpoint_id
    new = [(room, str(vid_of[row]), c) for (room, row), c in sorted(best.items())]
    new = [(room, vid, c) for room, vid, c in new if (room, vid) not in existing]
    if not new:
        return tm
    return TagMap(
        tm.viewpoints,
        list(tags) + [t for t, _, _ in new],
        list(vids) + [v for _, v, _ in new],
        [None if np.isnan(c) else float(c) for c in conf] + [c for _, _, c in new],
        tm.sources() + [INFERRED] * len(new),
    )
