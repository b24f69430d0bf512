"""Reading RAM / RAM++ checkpoints safely and loading them strictly into ``RamModel``.

Safety: files are read with ``torch.load(weights_only=True)`` only. A file that needs arbitrary
unpickling (e.g. one that stores an argparse Namespace as its ``config``) is refused with a
message offering the one-time conversion ``tagmap convert-ram-checkpoint --trust-checkpoint IN OUT``,
which unpickles it once, on the user's explicit word, and writes a weights-only file.

Strictness ("loads strictly"): after the upstream rename ``vision_multi`` -> ``tagging_head``, every
tagging-path key of the checkpoint must be a parameter of the model with the same shape, and
every parameter of the model must be in the checkpoint. Only these are set aside, by name:
- RAM's captioning parts ``tag_encoder.*`` and ``text_decoder.*`` (reported once, as a count);
- the Swin buffers ``relative_position_index`` / ``attn_mask``, which the model computes itself;
  a checkpoint's copies are compared with them and a difference is an error (wrong geometry).
"""

from __future__ import annotations

import logging
import pickle
import shlex
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from tagmap.errors import InputError, TagmapError
from tagmap.taggers.ram.model import RamArchitecture, RamModel

LOG = logging.getLogger(__name__)

CAPTIONING_PREFIXES = ("tag_encoder.", "text_decoder.")
LEGACY_RENAMES = (("vision_multi", "tagging_head"),)
BUFFER_SUFFIXES = (".relative_position_index", ".attn_mask")


def conversion_command(path: str | Path) -> str:
    """The command a user runs once to turn a pickled checkpoint into a weights-only one."""
    source = Path(path)
    target = source.with_name(source.stem + "_weights_only" + (source.suffix or ".pth"))
    return f"tagmap convert-ram-checkpoint --trust-checkpoint {shlex.quote(str(source))} {shlex.quote(str(target))}"


class UnsafeCheckpointError(TagmapError):
    """The checkpoint does not load with ``weights_only=True``."""


@dataclass
class LoadReport:
    """What loading a checkpoint did with each of its keys."""

    path: str
    consumed: list[str] = field(default_factory=list)  # parameters set from the checkpoint
    ignored_captioning: list[str] = field(default_factory=list)  # tag_encoder.* / text_decoder.*
    checked_buffers: list[str] = field(default_factory=list)  # buffers compared with computed ones
    renamed: dict[str, str] = field(default_factory=dict)  # old name -> new name

    def summary(self) -> str:
        """One line for logs and the manifest."""
        parts = [f"{len(self.consumed)} tagging-path tensors loaded"]
        if self.ignored_captioning:
            parts.append(f"{len(self.ignored_captioning)} captioning tensors (tag_encoder.*, text_decoder.*) ignored")
        if self.checked_buffers:
            parts.append(f"{len(self.checked_buffers)} stored buffers matched the computed ones")
        if self.renamed:
            parts.append(f"{len(self.renamed)} keys renamed vision_multi -> tagging_head")
        return f"{self.path}: " + ", ".join(parts)


def _torch_load(path: Path, weights_only: bool) -> Any:
    """torch.load on CPU, memory-mapped when the file format allows (official files are GBs)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=weights_only, mmap=True)
    except RuntimeError as exc:
        if "mmap" not in str(exc):
            raise
        return torch.load(path, map_location="cpu", weights_only=weights_only)


def _looks_like_torch_file(path: Path) -> bool:
    """A torch.save file is a zip archive (torch >= 1.6) or starts with a pickle protocol byte."""
    if zipfile.is_zipfile(path):
        return True
    with path.open("rb") as handle:
        return handle.read(1) == b"\x80"


def _weights_only_reason(exc: Exception) -> str:
    """The useful part of torch's long weights-only error, e.g. 'Unsupported global: GLOBAL argparse.Namespace'."""
    for line in str(exc).splitlines():
        if "Unsupported global" in line:
            return line.strip().removeprefix("WeightsUnpickler error: ").split(" was not an allowed global")[0]
    return "it stores objects other than tensors"


def extract_state_dict(container: Any, path: str | Path) -> dict[str, torch.Tensor]:
    """The model state dict inside a checkpoint: its ``'model'`` entry (upstream's layout), a
    ``'state_dict'`` entry, or the dict itself when it maps names to tensors."""
    if isinstance(container, Mapping):
        for key in ("model", "state_dict"):
            inner = container.get(key)
            if isinstance(inner, Mapping):
                container = inner
                break
        tensors = {str(k): v for k, v in container.items() if isinstance(v, torch.Tensor)}
        if tensors and len(tensors) == len(container):
            return tensors
    raise InputError(
        f"{path}: no model state dict found (expected a dict with a 'model' entry of tensors, as "
        "ram_swin_large_14m.pth); pass the official RAM / RAM++ checkpoint file"
    )


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a checkpoint with ``weights_only=True`` and return its model state dict."""
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"{path}: checkpoint not found; pass the path of ram_swin_large_14m.pth / ram_plus_swin_large_14m.pth"
        )
    if not _looks_like_torch_file(path):
        raise InputError(
            f"{path}: not a torch checkpoint (neither a torch.save zip archive nor a pickle); download the file again"
        )
    try:
        container = _torch_load(path, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise UnsafeCheckpointError(
            f"{path}: does not load with torch.load(weights_only=True) ({_weights_only_reason(exc)}). If you "
            f"trust this file, convert it once to a weights-only file: {conversion_command(path)} "
            "and pass the new file as --checkpoint"
        ) from exc
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(
            f"{path}: not a readable torch checkpoint ({reason}); the usual causes are a truncated download "
            "(upstream RAM issue #105) or a git-lfs pointer file saved instead of the checkpoint "
            "(\"invalid load key, 'v'\", upstream issue #17): download the file again"
        ) from exc
    return extract_state_dict(container, path)


def _apply_renames(state_dict: Mapping[str, torch.Tensor], report: LoadReport) -> dict[str, torch.Tensor]:
    renamed: dict[str, torch.Tensor] = {}
    for key, tensor in state_dict.items():
        new_key = key
        for old, new in LEGACY_RENAMES:
            new_key = new_key.replace(old, new)
        if new_key != key:
            report.renamed[key] = new_key
        renamed[new_key] = tensor
    return renamed


def load_into_model(
    model: RamModel, state_dict: Mapping[str, torch.Tensor], path: str | Path = "checkpoint"
) -> LoadReport:
    """Load ``state_dict`` strictly into ``model`` (which may live on the meta device).

    Parameters are assigned (no copy; float32), buffers are computed on CPU, and stored buffers
    are compared with the computed ones. Raises ``InputError`` naming the first offending keys.
    """
    report = LoadReport(path=str(path))
    state_dict = _apply_renames(state_dict, report)
    buffer_names = model.buffer_names()
    model_params = dict(model.named_parameters())

    tagging: dict[str, torch.Tensor] = {}
    stored_buffers: dict[str, torch.Tensor] = {}
    unexpected: list[str] = []
    for key, tensor in state_dict.items():
        if key.startswith(CAPTIONING_PREFIXES):
            report.ignored_captioning.append(key)
        elif key in buffer_names or (key.endswith(BUFFER_SUFFIXES) and key not in model_params):
            stored_buffers[key] = tensor
        elif key in model_params:
            tagging[key] = tensor
        else:
            unexpected.append(key)
    missing = sorted(set(model_params) - set(tagging))
    mismatched = [
        f"{key} {tuple(tagging[key].shape)} vs model {tuple(model_params[key].shape)}"
        for key in sorted(tagging)
        if tuple(tagging[key].shape) != tuple(model_params[key].shape)
    ]
    problems = []
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys (e.g. {', '.join(sorted(unexpected)[:3])})")
    if missing:
        problems.append(f"{len(missing)} missing keys (e.g. {', '.join(missing[:3])})")
    if mismatched:
        problems.append(f"{len(mismatched)} shape mismatches (e.g. {'; '.join(mismatched[:3])})")
    if problems:
        arch = model.architecture
        raise InputError(
            f"{path}: does not match the {'RAM++' if arch.plus else 'RAM'} architecture being built "
            f"({arch.image_size} px, Swin embed {arch.swin.embed_dim}, {arch.num_tags} tags): "
            + "; ".join(problems)
            + ". Use the tagger that fits the file (ram vs ram_plus), a matching --model-config, "
            "and a tag list with one line per tag of the checkpoint"
        )

    placeholders = {name: torch.zeros(buf.shape, dtype=buf.dtype) for name, buf in model.named_buffers()}
    float_tensors = {k: (v.float() if v.is_floating_point() else v) for k, v in tagging.items()}
    model.load_state_dict({**float_tensors, **placeholders}, strict=True, assign=True)
    model.compute_buffers()
    computed = dict(model.named_buffers())
    for key, stored in stored_buffers.items():
        reference = computed.get(key)
        if (
            reference is None
            or tuple(stored.shape) != tuple(reference.shape)
            or not torch.equal(stored.to(reference.dtype), reference)
        ):
            raise InputError(
                f"{path}: stored buffer {key} differs from the one computed for this architecture "
                "(different image size or window?); use the matching --model-config"
            )
        report.checked_buffers.append(key)
    report.consumed = sorted(tagging)
    return report


def build_and_load(
    architecture: RamArchitecture, state_dict: Mapping[str, torch.Tensor], path: str | Path = "checkpoint"
) -> tuple[RamModel, LoadReport]:
    """Build the model on the meta device (no init cost, no double memory) and load it strictly."""
    with torch.device("meta"):
        model = RamModel(architecture)
    report = load_into_model(model, state_dict, path)
    model.eval()
    LOG.info("%s", report.summary())
    return model, report


def load_full_container(path: str | Path) -> Any:
    """Unpickle a checkpoint WITHOUT weights_only (runs code from the file): only for conversion
    of a file the user has explicitly trusted."""
    return _torch_load(Path(path), weights_only=False)


def convert_to_weights_only(source: str | Path, target: str | Path, drop_captioning: bool = False) -> tuple[int, int]:
    """Unpickle ``source`` fully (runs code from the file: only on the user's explicit trust) and
    write its model tensors as ``{"model": state_dict}`` to ``target``, atomically; checks that
    ``target`` loads weights-only. Returns (tensors written, captioning tensors dropped)."""
    from tagmap.mapdir.atomic import atomic_path

    source, target = Path(source), Path(target)
    try:
        container = load_full_container(source)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is reported as one line
        raise InputError(f"{source}: cannot be read by torch.load ({type(exc).__name__}: {exc})") from exc
    state_dict = extract_state_dict(container, source)
    del container
    dropped = 0
    if drop_captioning:
        kept = {k: v for k, v in state_dict.items() if not k.startswith(CAPTIONING_PREFIXES)}
        dropped = len(state_dict) - len(kept)
        state_dict = kept
    with atomic_path(target) as tmp:
        torch.save({"model": state_dict}, tmp)
    written = read_checkpoint(target)  # proves the result loads with weights_only=True
    return len(written), dropped


def checkpoint_kind(state_dict: Mapping[str, object]) -> str | None:
    """``ram_plus`` (has ``reweight_scale``, the description re-weighting), ``ram`` (label_embed
    but no re-weighting) or None (neither)."""
    if "reweight_scale" in state_dict:
        return "ram_plus"
    if "label_embed" in state_dict:
        return "ram"
    return None


def wrong_tagger_message(path: str | Path, kind: str | None, tagger: str) -> str | None:
    """The one line for a RAM++ file given to the RAM tagger (or the reverse), else None."""
    if kind is None or kind == tagger:
        return None
    if kind == "ram_plus":
        return f"{path}: this is a RAM++ checkpoint: use --tagger ram_plus (model ram_plus_swin_large_14m)"
    return f"{path}: this is a RAM checkpoint: use --tagger ram (model ram_swin_large_14m)"
