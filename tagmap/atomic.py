"""Atomic file output: a file appears complete under its final name or not at all."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    The temporary name starts with ``.`` and ends with ``.tmp`` (plus ``suffix``, for writers
    that infer a format from it), so a crash leaves at most a hidden ``*.tmp`` file that
    ``remove_stale_temporaries`` clears. On error the temporary file is removed.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp" + suffix, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; artifacts get the usual permissions
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def replace_dir(new: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Put the finished folder ``new`` under the name ``final`` by renames: an existing ``final``
    is first moved aside to a hidden ``.NAME.old-<host>-<pid>-<id>`` and deleted afterwards, so
    ``final`` is always either the old or the new folder, complete."""
    import shutil
    import socket
    import uuid

    new, final = Path(new), Path(final)
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        os.replace(final, old)
    os.replace(new, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for the values artifacts and stage records hold: numpy scalars
    and arrays, paths, sets and tuples, and objects with ``to_dict()``."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def save_figure_atomic(fig: Any, path: str | os.PathLike) -> Path:
    """Save a matplotlib figure as PNG atomically."""
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete temporaries left by an interrupted ``atomic_path`` in ``folder`` (recursively)."""
    removed: list[Path] = []
    root = Path(folder)
    if not root.exists():
        return removed
    for p in root.rglob(".*.tmp*"):
        if p.is_file():
            p.unlink()
            removed.append(p)
    return removed


def write_json_atomic(path: str | os.PathLike, value: Any) -> None:
    """``value`` as indented JSON (numpy values and paths converted), written atomically."""
    import json

    write_text_atomic(path, json.dumps(value, indent=1, default=json_default) + "\n")
