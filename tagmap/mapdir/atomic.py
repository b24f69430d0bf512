"""Atomic file output: a file appears complete under its final name or not at all."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    The temporary is ``.<name>.tmp-<host>-<pid>-<random><suffix>`` (``suffix`` for writers that
    infer a format from it): hidden, and naming the process that made it, so a crash leaves at
    most a temporary that a later run removes only when its process is dead
    (:func:`is_stale_temporary`); nothing else hidden is ever touched. On error it is removed.
    The temporary's path is absolute: writers that expand ``~`` (pyarrow does) cannot move it into
    the home folder when ``path`` is a folder literally named ``~``.
    """
    final = Path(os.path.abspath(path))
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.tmp-{process_tag()}-", suffix=suffix, dir=final.parent)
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


def process_tag() -> str:
    """``<host>-<pid>``: what temporaries are named by, so only a dead process's are removed."""
    import socket

    return f"{socket.gethostname()}-{os.getpid()}"


_TEMPORARY = re.compile(
    r"^\.(?P<final>.+)\.(?P<kind>tmp|old)-(?P<host>.+)-(?P<pid>\d+)-(?P<id>[A-Za-z0-9_]+)(?:\.\w+)?$"
)


def parse_temporary(name: str) -> tuple[str, str, int] | None:
    """``(final name, host, pid)`` of a temporary this module (or ``replace_dir``) names, else None."""
    m = _TEMPORARY.match(name)
    return (m.group("final"), m.group("host"), int(m.group("pid"))) if m else None


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_stale_temporary(name: str, finals: Iterable[str] | None = None) -> bool:
    """A temporary of a dead process on this host (and, with ``finals``, of one of those names)."""
    import socket

    parsed = parse_temporary(name)
    if parsed is None:
        return False
    final, host, pid = parsed
    if finals is not None and final not in set(finals):
        return False
    return host == socket.gethostname() and not pid_alive(pid)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def replace_dir(new: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Put the finished folder ``new`` under the name ``final`` by renames: an existing ``final``
    is first moved aside to a hidden ``.NAME.old-<host>-<pid>-<id>`` and deleted afterwards, so
    ``final`` is always either the old or the new folder, complete."""
    import uuid

    new, final = Path(new), Path(final)
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old-{process_tag()}-{uuid.uuid4().hex[:6]}"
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


def temporary_path(final: str | os.PathLike) -> Path:
    """A hidden temporary beside ``final`` named by this process (``.NAME.tmp-<host>-<pid>-<id>``),
    for folders and for files written in several steps: a later run removes it only when that
    process is dead (:func:`is_stale_temporary`)."""
    import uuid

    final = Path(final)
    return final.parent / f".{final.name}.tmp-{process_tag()}-{uuid.uuid4().hex[:6]}"


def remove_temporaries(
    folder: str | os.PathLike, finals: Iterable[str] | None = None, *, live: bool = False
) -> list[Path]:
    """The one cleanup of temporaries: remove those in ``folder`` and return them.

    By default the entries of ``folder`` itself (not below it), files or folders, that are
    temporaries of dead processes of this host (:func:`is_stale_temporary`; with ``finals``, only
    temporaries of those final names): what a kill left; other processes' stay. ``live=True`` is
    for a folder only this process writes (a stage's temporary folder before it is renamed, work
    it resumes): every hidden ``.NAME.tmp*`` file anywhere below it, whoever made it.
    """
    root = Path(folder)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    if live:
        for p in root.rglob(".*.tmp*"):
            if p.is_file():
                p.unlink()
                removed.append(p)
        return removed
    for p in root.iterdir():
        if is_stale_temporary(p.name, finals):
            remove_path(p)
            removed.append(p)
    return removed


def remove_aside(path: str | os.PathLike) -> bool:
    """Delete a file or folder by renaming it to a temporary first, so a kill never leaves a folder
    under its name with files missing; False when it could not be renamed (gone, or busy)."""
    aside = temporary_path(path)
    try:
        os.replace(path, aside)
    except OSError:
        return False
    remove_path(aside)
    return True


def remove_path(p: Path) -> None:
    """Remove a file or a folder tree (what is already gone is fine)."""
    shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)


def write_json_atomic(path: str | os.PathLike, value: Any) -> None:
    """``value`` as indented JSON (numpy values and paths converted), written atomically."""
    import json

    write_text_atomic(path, json.dumps(value, indent=1, default=json_default) + "\n")
