"""Downloadable tagger models: specs, the models folder, download / add / verify, and lookup by name.

``tagmap models list|download|add|verify`` (tagmap/cli/models.py) is the command line of this
package; ``create_tagger`` hands a RAM tagger a registered model's files through :func:`registered_files`
when no checkpoint path is given (``--tagger ram_plus`` alone, or with ``--tagger-model NAME``);
the tagger itself never looks in the store. docs/taggers.md ("Models")
describes the folder, the record and the checks. Importing this package is cheap (no torch, no
huggingface_hub).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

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
from tagmap.models.specs import BUILTIN_SPECS, DEFAULT_MODELS, TAGGERS, ModelSpec
from tagmap.resources import shipped_ram_vocabulary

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
    "registered_files",
    "resolve",
    "shipped_vocabulary",
    "verify",
]


def shipped_vocabulary() -> tuple[Path, Path]:
    """The official RAM tag list and thresholds shipped in ``data/ram/``, sha256-checked."""
    return shipped_ram_vocabulary()


def registered_files(tagger: str, keywords: Mapping[str, Any]) -> dict[str, Any]:
    """A RAM tagger's constructor keywords with a registered model's files: when no ``checkpoint``
    is given, model ``keywords["model"]`` (default: the tagger's, ``DEFAULT_MODELS``) is looked up
    (:func:`resolve`): its checkpoint, model config, tag list and thresholds (paths given
    explicitly win) and ``model_info`` (the manifest's ``tagger.model``). Other taggers, or an
    explicit checkpoint: the keywords unchanged. The factory side of ``create_tagger``."""
    out = dict(keywords)
    if tagger not in TAGGERS or out.get("checkpoint") is not None:
        return out
    resolved = resolve(out.pop("model", None), tagger)
    out["checkpoint"] = resolved.checkpoint
    for key in ("model_config", "tag_list", "thresholds"):
        if out.get(key) is None:
            out[key] = getattr(resolved, key)
    out["model_info"] = resolved.info
    return out
