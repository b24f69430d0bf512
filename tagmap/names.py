"""What a tag name may be, checked once at the edge, and how any name is shown on a terminal.

The rule (docs/artifacts.md, "Tag names"): a tag is the string left after whitespace
normalisation (every run of Unicode whitespace, newlines and tabs included, becomes one space;
leading and trailing spaces go), and it must then be

- non-empty,
- free of control characters: Unicode category Cc and the bidirectional controls U+200E/U+200F,
  U+202A-U+202E and U+2066-U+2069 (they reorder what a terminal or a page shows),
- at most ``MAX_TAG_CHARS`` (200) characters.

Our readers and taggers call :func:`tag_name` on every name they produce (a labels table, a
tag list, a class table): whitespace is normalised silently, anything else is refused in one
line naming the file and the fix, so a build never publishes a tag its own readers cannot serve.
Maps written by other tools are read as they are and never refused for their names: whatever
prints them escapes them (:func:`printable`). Standard library only.
"""

from __future__ import annotations

import re
import unicodedata

from tagmap.errors import InputError

MAX_TAG_CHARS = 200
BIDI_CONTROLS = frozenset("\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")
# every control character (Cc: C0, DEL, C1) and the bidi controls, except newline and tab
_TERMINAL_UNSAFE = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f\u200e\u200f\u202a-\u202e\u2066-\u2069]")


def is_control(ch: str) -> bool:
    """A character that moves the cursor, rings, recolours or reorders text (Cc, bidi controls)."""
    return ch in BIDI_CONTROLS or unicodedata.category(ch) == "Cc"


def normalise_whitespace(text: str) -> str:
    """Every run of Unicode whitespace (newlines, tabs, NBSP ...) as one space, ends stripped."""
    return " ".join(str(text).split())


def tag_problem(name: object) -> str | None:
    """Why ``name`` (after whitespace normalisation) is not a valid tag, or None."""
    if not isinstance(name, str):
        return f"is a {type(name).__name__}, not text"
    norm = normalise_whitespace(name)
    if not norm:
        return "is empty (or only whitespace)"
    bad = next((ch for ch in norm if is_control(ch)), None)
    if bad is not None:
        return f"holds the control character U+{ord(bad):04X}"
    if len(norm) > MAX_TAG_CHARS:
        return f"is {len(norm)} characters long (at most {MAX_TAG_CHARS})"
    return None


def tag_name(name: object, where: str, fix: str = "rename it") -> str:
    """``name`` as a tag (whitespace normalised), else one ``InputError`` line naming ``where``."""
    problem = tag_problem(name)
    if problem is not None:
        raise InputError(f"{where}: the tag name {printable(str(name), limit=60)} {problem}; {fix}")
    return normalise_whitespace(str(name))


def printable(text: object, limit: int | None = None, keep_newlines: bool = False, quote: bool = True) -> str:
    """``text`` safe for a terminal: control characters as ``\\n``, ``\\x1b``, ``\\u202e`` escapes.

    ``quote`` wraps the result as ``'...'`` (a name inside a sentence); ``keep_newlines`` keeps
    line breaks (help text, multi-line answers); ``limit`` cuts to that many characters with an
    ellipsis.
    """
    s = str(text)
    if limit is not None and len(s) > limit:
        s = s[: max(limit - 3, 0)] + "..."
    out = []
    for ch in s:
        if keep_newlines and ch == "\n":
            out.append(ch)
        elif ch == "\\" and quote:
            out.append("\\\\")
        elif is_control(ch):
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r"}.get(ch) or _escape(ch))
        else:
            out.append(ch)
    body = "".join(out)
    return f"'{body}'" if quote else body


def terminal_text(text: str) -> str:
    """``text`` with every control character but newline and tab escaped (what ``tagmap``'s own
    terminal streams do to everything written to them, ``tagmap.terminal``)."""
    return _TERMINAL_UNSAFE.sub(lambda m: {"\r": "\\r"}.get(m.group()) or _escape(m.group()), text)


def _escape(ch: str) -> str:
    code = ord(ch)
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"
