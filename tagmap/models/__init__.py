"""Downloadable tagger models: specs, the models folder, download / add / verify, and lookup by name.

``tagmap models list|download|add|verify`` (tagmap/cli/models.py) is the command line of this
package; ``RamTagger`` / ``RamPlusTagger`` call :func:`resolve` when no checkpoint path is given
(``--tagger ram_plus`` alone, or with ``--tagger-model NAME``). docs/taggers.md ("Models")
describes the folder, the record and the checks. Importing this package is cheap (no torch, no
huggingface_hub).
"""

from __future__ import annotations

from pathlib import Path

from tagmap.models.registry import (
    ResolvedModel,
    add,
    all_specs,
    download,
    download_command,
    get_spec,
    list_rows,
    models_folder,
    read_record,
    resolve,
    verify,
)
from tagmap.models.specs import BUILTIN_SPECS, DEFAULT_MODELS, RAM_TAG_LIST, RAM_THRESHOLDS, REPO_DATA, ModelSpec

__all__ = [
    "BUILTIN_SPECS",
    "DEFAULT_MODELS",
    "ModelSpec",
    "ResolvedModel",
    "add",
    "all_specs",
    "download",
    "download_command",
    "get_spec",
    "list_rows",
    "models_folder",
    "read_record",
    "resolve",
    "shipped_vocabulary",
    "verify",
]


def shipped_vocabulary() -> tuple[Path, Path]:
    """The official RAM tag list and thresholds shipped in ``data/ram/``, sha256-checked."""
    from tagmap.errors import TagmapError
    from tagmap.models.specs import sha256_file

    paths = []
    for ref in (RAM_TAG_LIST, RAM_THRESHOLDS):
        path = REPO_DATA / str(ref.data)
        if not path.is_file() or sha256_file(path) != ref.sha256:
            raise TagmapError(
                f"{path}: missing or not the upstream file (sha256 {ref.sha256[:12]}... expected); "
                "reinstall tagmap (`make setup`)"
            )
        paths.append(path)
    return paths[0], paths[1]
