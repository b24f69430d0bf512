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
