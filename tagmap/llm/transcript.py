"""Conversation transcripts: JSON Lines, one record per line, appended and flushed as the
conversation goes (a crash keeps what happened so far). Records: ``session`` (map, run hash,
server URL without credentials, model), ``message`` (every chat message: system, user, assistant
with its tool calls, tool results), ``error``, ``limit`` (a bound of the conversation stopped the
turn), ``result`` (what ``ask`` returned). Secrets given to
the writer (the API key) are replaced by ``[redacted]`` wherever they would appear."""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

REDACTED = "[redacted]"


def default_path(map_dir: str | os.PathLike, kind: str) -> Path:
    from tagmap.grounding.paths import transcripts_dir

    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
    return transcripts_dir(map_dir) / f"{kind}-{stamp}-{os.getpid()}.jsonl"


class Transcript:
    def __init__(self, path: str | os.PathLike, secrets: Iterable[str] = ()) -> None:
        self.path = Path(path)
        self.secrets = [s for s in secrets if s and len(s) >= 4]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (open for the object's life; close())

    def write(self, kind: str, **fields: Any) -> None:
        rec = {"type": kind, "utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ"), **fields}
        line = json.dumps(rec, ensure_ascii=False, default=str)
        for s in self.secrets:
            line = line.replace(s, REDACTED)
            line = line.replace(json.dumps(s)[1:-1], REDACTED)
        self._fh.write(line + "\n")
        self._fh.flush()

    def message(self, msg: dict) -> None:
        self.write("message", message=msg)

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> Transcript:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read(path: str | os.PathLike) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text(encoding="utf-8").splitlines() if line.strip()]
