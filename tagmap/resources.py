"""Where the package's data files are: ``data/`` and ``schemas/`` of the repository, installed as
the package data ``tagmap.data`` and ``tagmap.schemas`` (pyproject's ``package-dir``), so a
checkout, an editable install and a wheel read the same files."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def data_dir() -> Path:
    """The folder of ``data/`` (ImageNet classes, tag tables, the RAM vocabulary, queries, ...)."""
    return Path(str(files("tagmap.data")))


def schemas_dir() -> Path:
    """The folder of ``schemas/`` (the artifacts' JSON schemas)."""
    return Path(str(files("tagmap.schemas")))


# the official RAM tag list and thresholds (Apache-2.0 data, ../shared/data/ram-vocabulary/README.md)
RAM_TAG_LIST = "ram/ram_tag_list.txt"
RAM_TAG_LIST_SHA256 = "5d96d2f7225527480ad773aaac76b6e5c08a18adf6eae9ca7d2ab923d5e7bd8b"
RAM_THRESHOLDS = "ram/ram_tag_list_threshold.txt"
RAM_THRESHOLDS_SHA256 = "b6f81d0de1bc7f9c251af512c413eae976c77dbfbadf700d4e3d90510f4c6447"


def shipped_ram_vocabulary() -> tuple[Path, Path]:
    """The official RAM tag list and thresholds shipped in ``data/ram/``, sha256-checked."""
    import hashlib

    from tagmap.errors import TagmapError

    paths = []
    for name, sha256 in ((RAM_TAG_LIST, RAM_TAG_LIST_SHA256), (RAM_THRESHOLDS, RAM_THRESHOLDS_SHA256)):
        path = data_dir() / name
        if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != sha256:
            raise TagmapError(
                f"{path}: missing or not the upstream file (sha256 {sha256[:12]}... expected); reinstall tagmap "
                "(`make setup`)"
            )
        paths.append(path)
    return paths[0], paths[1]
