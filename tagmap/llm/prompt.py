"""The system prompt: the paper's appendix prompt (``data/llm_system_prompt.txt``, a
``string.Template`` with ``$tags`` and ``$tag_note``) with the map's tags as ``[id] - [tag]``,
most-seen first. Long vocabularies get a budget: at most ``max_tags`` tags and ``max_chars``
characters of tag list; the prompt then says how many are left out and that ``search_tags`` finds
them.

Presets: ``default`` adds ``NOT_FOUND`` after the paragraph on setting the goal (the model may
answer that the map has nothing for the request, and sets no goal then); ``paper`` is the paper's
prompt as published."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from string import Template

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


def tag_lines(tags: Sequence[str], max_tags: int = MAX_PROMPT_TAGS, max_chars: int = MAX_PROMPT_CHARS) -> list[str]:
    lines, size = [], 0
    for i, t in enumerate(tags[:max_tags]):
        line = f"{i} - {t}"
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
