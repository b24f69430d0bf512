"""Reading the files of a map safely: only regular files, opened without blocking, JSON of bounded
depth, and output paths checked before anything is written (docs/artifacts.md, "Hostile input").

A FIFO, a socket or a device named ``tags.parquet`` would make ``open()`` wait for a writer for
ever (or read without end); ``read_regular`` opens with ``O_NONBLOCK`` and refuses anything that
is not a regular file in one line. ``read_json`` turns what ``json`` cannot read (bad bytes,
nesting deeper than Python's recursion limit) into one line too. ``check_output_file`` is the rule
of every ``-o FILE``: its folder must exist, it is not a folder, and it is not a file of a map
(``--out-dir DIR`` options create their folder; they do not use this). Standard library only.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

from tagmap.errors import InputError

# the files and folders a map directory (or a pipeline OUT) holds: never the target of an -o FILE
MAP_FILES = frozenset(
    {
        "viewpoints.parquet",
        "tags.parquet",
        "proposals.parquet",
        "pose_graph_nodes.parquet",
        "pose_graph_edges.parquet",
        "manifest.json",
        "mesh.ply",
        "build-status.json",
        "build.log",
        "build.lock",
        "tagmap-scene.json",
    }
)
MAP_DIRS = frozenset({"stages", "cache"})
MAP_MARKERS = ("manifest.json", "viewpoints.parquet", "tagmap-scene.json")


def local_path(path: str | os.PathLike) -> str:
    """``path`` as an absolute local path, for libraries that would read ``~`` as the home folder
    (pyarrow's file system resolution does): a folder literally named ``~`` stays that folder."""
    return os.path.abspath(os.fspath(path))


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def read_regular(path: str | os.PathLike, fix: str = "replace it with the file itself") -> bytes:
    """The bytes of ``path``, which must be a regular file (symbolic links followed); a FIFO,
    socket, device or folder is refused in one line without waiting on it."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputError(f"{p}: not found") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a folder, not a file; {fix}") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot be read ({exc.strerror or exc}); check its permissions") from None
    with os.fdopen(fd, "rb") as fh:
        mode = os.fstat(fh.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise InputError(f"{p}: is {_kind(mode)}, not a file; {fix}")
        try:
            return fh.read()
        except OSError as exc:
            raise InputError(f"{p}: cannot be read ({exc.strerror or exc}); check the disk") from None


def read_json(path: str | os.PathLike, fix: str) -> Any:
    """``path`` parsed as JSON (a regular file, UTF-8), else one ``InputError`` line ending in ``fix``."""
    p = Path(path)
    data = read_regular(p, fix)
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{p}: not UTF-8 text; {fix}") from None
    except RecursionError:
        raise InputError(f"{p}: its JSON is nested too deeply to read; {fix}") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON ({exc}); {fix}") from None


def is_map_folder(folder: str | os.PathLike) -> bool:
    """A map directory or a pipeline OUT (its manifest, viewpoints or scene record is there)."""
    d = Path(folder)
    return any((d / m).exists() for m in MAP_MARKERS)


def check_output_file(path: str | os.PathLike, flag: str = "-o", example: str = "out") -> Path:
    """The rule of an output file (``-o FILE``): its folder exists (it is not created), it is not
    a folder, and it is not one of a map's own files or inside one of a map's folders.
    ``example``: a file name for the messages (``view.html``)."""
    p = Path(path)
    if str(path) == "" or p.name in ("", ".", ".."):
        raise InputError(f"{flag} {str(path)!r}: give a file name, e.g. {flag} {example}")
    parent = p.parent
    if not parent.is_dir():
        what = "is not a folder" if parent.exists() else "does not exist"
        raise InputError(f"{flag} {p}: the folder {parent} {what}; create it first (mkdir -p {parent})")
    if p.is_dir():
        raise InputError(f"{flag} {p}: is a folder; give a file name inside it, e.g. {flag} {p / example}")
    if p.exists() and not p.is_file():
        raise InputError(f"{flag} {p}: is {_kind(p.stat().st_mode)}; give a regular file name")
    resolved = p.resolve()
    for folder in [resolved.parent, *resolved.parent.parents]:
        if folder.name in MAP_DIRS and is_map_folder(folder.parent):
            raise InputError(
                f"{flag} {p}: is inside the folder {folder.name}/ of the map {folder.parent}; write it elsewhere"
            )
    if is_map_folder(resolved.parent) and (
        resolved.name in MAP_FILES or resolved.name in _listed(resolved.parent / "manifest.json")
    ):
        raise InputError(
            f"{flag} {p}: is the map's own {resolved.name} (in {resolved.parent}); writing it would replace the "
            "map's file; give another name or folder"
        )
    return p


def _listed(manifest: Path) -> set[str]:
    """The file names a manifest lists (none when it cannot be read)."""
    try:
        doc = read_json(manifest, "")
    except InputError:
        return set()
    files = doc.get("files") if isinstance(doc, dict) else None
    return {str(k) for k in files} if isinstance(files, dict) else set()
