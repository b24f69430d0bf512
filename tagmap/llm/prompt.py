"""The system prompt: the paper's appendix prompt (``data/llm_system_prompt.txt``, a
``string.Template`` with ``$tags`` and ``$tag_note``) with the map's tags as ``[id] - [tag]``,
most-seen first. Long vocabularies get a budget: at most ``max_tags`` tags and ``max_chars``
characters of tag list; the prompt then says how many are left out and that ``search_tags`` finds
them.

Tags are data pasted into the prompt: a tag that is a plain name (``tagmap.names``: no control
characters, whitespace as single spaces, at most 200 characters, not starting with a quote) is
listed as it is, the paper's ``12 - coffee table``; any other a map from elsewhere holds is
listed as a JSON string (``13 - "line\\nbreak"``), so it can neither add lines of its own nor
reorder text; a name over 200 characters is left out of the list (counted among those
``search_tags`` finds), so one long tag cannot use up the budget of the others.

Presets: ``default`` adds ``NOT_FOUND`` after the paragraph on setting the goal (the model may
answer that the map has nothing for the request, and sets no goal then); ``paper`` is the paper's
prompt as published."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from string import Template

from tagmap.names import MAX_TAG_CHARS, normalise_whitespace, tag_problem
from tagmap.resources import data_dir

DATA_DIR = data_dir()
PROMPT_FILE = DATA_DIR / "llm_system_prompt.txt"
MAX_PROMPT_TAGS = 600
MAX_PROMPT_CHARS = 12_000
PRESETS = ("default", "paper")
NOT_FOUND = (
    " If no tag of the map fits the request, do not set a navigation goal: say that it is not in this map, "
    "and name the nearest tags."
)


def prompt_tag(tag: str) -> str | None:
    """A tag as the prompt lists it: as it is, quoted as JSON, or None (too long to list)."""
    tag = str(tag)
    if len(tag) > MAX_TAG_CHARS:
        return None
    if tag_problem(tag) is None and tag == normalise_whitespace(tag) and not tag.startswith('"'):
        return tag
    return json.dumps(tag)


def tag_lines(tags: Sequence[str], max_tags: int = MAX_PROMPT_TAGS, max_chars: int = MAX_PROMPT_CHARS) -> list[str]:
    lines, size = [], 0
    listable = [shown for shown in map(prompt_tag, tags) if shown is not None]
    for i, shown in enumerate(listable[:max_tags]):
        line = f"{i} - {shown}"
        if size + len(line) + 1 > max_chars:
            break
        lines.append(line)
        size += len(line) + 1
    return lines


def system_prompt(
    tags: Sequence[str],
    max_tags: int = MAX_PROMPT_TAGS,
    max_chars: int = MAX_PROMPT_CHARS,
    template: str | Path | None = None,
    preset: str = "default",
) -> str:
    """The prompt for a map whose tags are ``tags`` (most-seen first)."""
    text = Path(template or PROMPT_FILE).read_text(encoding="utf-8")
    lines = tag_lines(list(tags), max_tags, max_chars)
    n_left = len(tags) - len(lines)
    note = ""
    if n_left > 0:
        note = (
            f"\nThe map has {len(tags)} tags; only the {len(lines)} seen from the most viewpoints are listed "
            f"below. The other {n_left} are not listed: find them with search_tags(text).\n"
        )
    not_found = NOT_FOUND if preset != "paper" else ""
    return Template(text).safe_substitute(tags="\n".join(lines), tag_note=note, not_found=not_found).rstrip() + "\n"
