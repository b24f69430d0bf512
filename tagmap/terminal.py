"""What ``tagmap`` writes to a terminal cannot steer it, whatever a map or a server put in its text.

Tag names, folder names, proposal ids, LLM answers and server messages reach the screen through
``print`` and logging; a name holding ``ESC [ 31 m``, ``ESC ] 0 ;`` (window title), a bell, a
carriage return or a right-to-left override would recolour, retitle, ring, overwrite or reorder
what the user reads. ``escaped_output()`` (the console script wraps every command in it) puts
:class:`EscapingStream` over ``sys.stdout`` and ``sys.stderr``: every control character but
newline and tab is written as its escape (``\\x1b``, ``\\r``, ``\\u202e``; ``tagmap.names``), so
help text keeps its lines and tab-separated rows their columns. The one exception is tqdm's
progress bars, whose writes begin with the carriage return that redraws their line: a write made
by tqdm keeps a leading ``\\r``. Where a name sits inside a line (rows, sentences), the command
also quotes it with ``tagmap.names.printable`` so a newline or tab in it cannot fake a row.
Binary output (``sys.stdout.buffer``) is passed through. Standard library only.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from types import FrameType
from typing import Any, TextIO

from tagmap.names import terminal_text


class EscapingStream:
    """A text stream that writes ``terminal_text(s)`` to the stream it wraps."""

    def __init__(self, stream: TextIO) -> None:
        self.wrapped = stream

    def write(self, s: str) -> int:
        text = str(s)
        keep = ""
        if text.startswith("\r") and _from_tqdm():
            keep, text = "\r", text[1:]
        self.wrapped.write(keep + terminal_text(text))
        return len(s)

    def writelines(self, lines) -> None:
        for line in lines:
            self.write(line)

    def __getattr__(self, name: str) -> Any:  # fileno, flush, isatty, buffer, encoding, ...
        return getattr(self.wrapped, name)


def _from_tqdm() -> bool:
    frame: FrameType | None = sys._getframe(2)  # write <- the caller
    for _ in range(3):  # tqdm's status printer calls through its own write wrapper
        if frame is None:
            return False
        if str(frame.f_globals.get("__name__", "")).startswith("tqdm"):
            return True
        frame = frame.f_back
    return False


@contextlib.contextmanager
def escaped_output() -> Iterator[None]:
    """``sys.stdout`` and ``sys.stderr`` escape control characters while the block runs."""
    saved = sys.stdout, sys.stderr
    if not isinstance(sys.stdout, EscapingStream):
        sys.stdout = EscapingStream(sys.stdout)
    if not isinstance(sys.stderr, EscapingStream):
        sys.stderr = EscapingStream(sys.stderr)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved
