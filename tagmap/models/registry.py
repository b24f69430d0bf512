"""The models folder and the operations behind ``tagmap models``: download, add, verify, resolve.

The models folder (``TAGMAP_MODELS``, else ``$XDG_DATA_HOME/tagmap/models``, else
``~/.local/share/tagmap/models``) holds one small JSON record per registered model
(``<name>.json``: source, file path, sizes, hashes, verification result), the weights-only file
of a checkpoint that needed conversion (``<name>.weights_only.pth``), and optional user model
specs (``specs/*.json``). Downloaded checkpoints stay in the huggingface_hub cache; added files
stay where the user keeps them.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tagmap.models.checks as checks
from tagmap.errors import InputError, TagmapError
from tagmap.models.specs import (
    BUILTIN_SPECS,
    DEFAULT_MODELS,
    REPO_DATA,
    FileRef,
    ModelSpec,
    sha256_file,
    user_specs,
)

LOG = logging.getLogger(__name__)
RECORD_FORMAT = "tagmap-model-record/1"


def models_folder() -> Path:
    """``TAGMAP_MODELS``, else ``$XDG_DATA_HOME/tagmap/models``, else ``~/.local/share/tagmap/models``."""
    explicit = os.environ.get("TAGMAP_MODELS")
    if explicit:
        return Path(explicit).expanduser()
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data_home).expanduser() / "tagmap" / "models"


def all_specs() -> dict[str, ModelSpec]:
    """Built-in models first, then the user specs of the models folder."""
    return {**BUILTIN_SPECS, **user_specs(models_folder())}


def get_spec(name: str) -> ModelSpec:
    specs = all_specs()
    if name not in specs:
        raise InputError(f"unknown model {name!r}; known models: {', '.join(specs)} (see `tagmap models list`)")
    return specs[name]


def record_path(name: str) -> Path:
    return models_folder() / f"{name}.json"


def converted_path(name: str) -> Path:
    return models_folder() / f"{name}.weights_only.pth"


def read_record(name: str) -> dict[str, Any] | None:
    path = record_path(name)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(
            f"{path}: unreadable model record ({exc}); run `tagmap models verify {name}` or "
            f"delete it and add the model again"
        ) from None
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise InputError(f"{path}: not a tagmap model record ({RECORD_FORMAT}); delete it and add the model again")
    return record


def write_record(name: str, record: dict[str, Any]) -> Path:
    from tagmap.mapdir.atomic import atomic_path

    path = record_path(name)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(record, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    return path


def download_command(name: str) -> str:
    return f"tagmap models download {name}"


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _file_entry(path: Path, sha256: str | None = None) -> dict[str, Any]:
    stat = path.stat()
    return {
        "path": str(path),
        "bytes": stat.st_size,
        "mtime_ns": stat.st_mtime_ns,
        "sha256": sha256 if sha256 is not None else sha256_file(path),
    }


# --------------------------------------------------------------------------- small files


def _small_file(spec: ModelSpec, ref: FileRef, what: str, fetch: bool, known: dict | None) -> Path:
    """The path of a tag list / thresholds / config file, its sha256 checked against the spec."""
    if ref.data is not None:
        path = REPO_DATA / ref.data
        if not path.is_file():
            raise TagmapError(f"{path}: the {what} shipped with tagmap is missing; reinstall tagmap (`make setup`)")
    elif fetch:
        from tagmap.models.hub import fetch_small

        assert ref.repo_file is not None  # a FileRef names exactly one of data / repo_file
        path = fetch_small(
            spec.source,
            ref.repo_file,
            fix=f"download the model by other means and run `tagmap models add {spec.name} FILE` "
            f"(the spec is {spec.spec_file or spec.name})",
        ).path
    else:
        if not known or not Path(known.get("path", "")).is_file():
            raise InputError(
                f"model {spec.name}: its {what} ({ref.label}) is not on this machine; run "
                f"`{download_command(spec.name)}`"
            )
        path = Path(known["path"])
    digest = sha256_file(path)
    if digest != ref.sha256:
        raise InputError(
            f"{path}: the {what} of model {spec.name} has sha256 {digest[:12]}... but the spec pins "
            f"{ref.sha256[:12]}...; it is not the file the model needs (reinstall tagmap or download again)"
        )
    return path


def small_files(spec: ModelSpec, fetch: bool, record: dict | None = None) -> dict[str, Path]:
    """``tag_list``, ``thresholds`` and (custom specs) ``model_config``, each sha256-checked."""
    known = (record or {}).get("files", {})
    files = {
        "tag_list": _small_file(spec, spec.tag_list, "tag list", fetch, known.get("tag_list")),
        "thresholds": _small_file(spec, spec.thresholds, "thresholds file", fetch, known.get("thresholds")),
    }
    if spec.model_config is not None:
        files["model_config"] = _small_file(spec, spec.model_config, "model config", fetch, known.get("model_config"))
    return files


# --------------------------------------------------------------------------- checkpoint checks


def _tagger_class(spec: ModelSpec):
    from tagmap.taggers.ram import RamPlusTagger, RamTagger

    return RamPlusTagger if spec.tagger == "ram_plus" else RamTagger


def check_layout(spec: ModelSpec, state_dict, files: dict[str, Path], path: str | Path) -> dict[str, Any]:
    """Strict layout load of ``state_dict`` into the architecture ``spec`` fixes (no numerics).

    Built-in models (no model config) are checked against the official full-size architecture
    with the 4585-tag list: the exact key set and shapes of upstream's ``state_dict()``.
    """
    from tagmap.taggers.ram.checkpoint import build_and_load, checkpoint_kind, wrong_tagger_message

    message = wrong_tagger_message(path, checkpoint_kind(state_dict), spec.tagger)
    if message:
        raise InputError(f"{message}; it is not model {spec.name}")
    architecture, tags, _ = _tagger_class(spec)._architecture_and_vocabulary(
        files.get("model_config"), files["tag_list"], files["thresholds"]
    )
    model, report = build_and_load(architecture, state_dict, path)
    del model
    return {
        "tagging_tensors": len(report.consumed),
        "captioning_tensors_ignored": len(report.ignored_captioning),
        "stored_buffers_matched": len(report.checked_buffers),
        "keys_renamed": len(report.renamed),
        "architecture": "official full size (Swin-L 384 px)" if spec.full_size else "from the model config",
        "image_size": architecture.image_size,
        "num_tags": len(tags),
        "summary": report.summary(),
    }


def verify_checkpoint(
    spec: ModelSpec,
    path: Path,
    files: dict[str, Path],
    *,
    expected_size: int | None,
    expected_sha256: str | None,
    hub_etag: str | None,
    sha256: str | None,
    trust_checkpoint: bool,
    fix: str,
    converted_before: dict | None = None,
) -> dict[str, Any]:
    """All checks of one checkpoint file. Returns the record's ``checkpoint``,
    ``weights_only_file`` and ``verification`` entries; raises one InputError line on a failure."""
    from tagmap.taggers.ram.checkpoint import UnsafeCheckpointError, convert_to_weights_only, read_checkpoint

    checks.sniff(path, expected_size, fix)
    steps = []
    if expected_size is not None:
        steps.append(f"size {path.stat().st_size} bytes as expected")
    if sha256 is None:
        LOG.info("%s: computing sha256 of %s", path.name, checks.human_size(path.stat().st_size))
        sha256 = sha256_file(path)
    if hub_etag is not None:
        verdict = checks.matches_hub_etag(path, hub_etag, sha256)
        if verdict is False:
            raise InputError(
                f"{path}: its hash is not the hub's ({hub_etag[:12]}...): the file is corrupted or "
                f"not the one the hub serves; {fix}"
            )
        if verdict:
            steps.append("hash equals the hub's")
    if expected_sha256 is not None:
        if sha256 != expected_sha256:
            raise InputError(
                f"{path}: sha256 {sha256[:12]}... is not the {expected_sha256[:12]}... recorded for "
                f"model {spec.name}; the file changed or is another one; {fix}"
            )
        steps.append("sha256 equals the recorded one")
    converted = None
    load_path = path
    earlier = Path((converted_before or {}).get("path", ""))
    try:
        if converted_before and converted_before.get("converted_from_sha256") == sha256 and earlier.is_file():
            if sha256_file(earlier) != converted_before.get("sha256"):
                raise InputError(
                    f"{earlier}: the weights-only file converted earlier changed; delete it and run "
                    f"again with --trust-checkpoint"
                )
            converted = {**converted_before, **_file_entry(earlier, converted_before.get("sha256"))}
            load_path = earlier
            state_dict = read_checkpoint(earlier)
            steps.append("the weights-only file converted earlier has its recorded sha256 and loads weights-only")
        else:
            state_dict = read_checkpoint(path)
            steps.append("loads with torch.load(weights_only=True)")
    except UnsafeCheckpointError as exc:
        if not trust_checkpoint:
            raise InputError(
                f"{path}: does not load with torch.load(weights_only=True): converting it once to a weights-only "
                f"file unpickles it fully, which can run code stored in it; if you trust its source, run again "
                f"with --trust-checkpoint"
            ) from exc
        target = converted_path(spec.name)
        LOG.info("%s: converting once to the weights-only file %s (--trust-checkpoint)", path.name, target)
        count, dropped = convert_to_weights_only(path, target, drop_captioning=True)
        converted = {
            **_file_entry(target),
            "converted_from_sha256": sha256,
            "tensors": count,
            "captioning_tensors_dropped": dropped,
            "converted_utc": _utc(),
        }
        steps.append(f"converted to a weights-only file ({count} tensors) with --trust-checkpoint")
        load_path = target
        state_dict = read_checkpoint(target)
    layout = check_layout(spec, state_dict, files, load_path)
    del state_dict
    steps.append(
        f"strict layout: {layout['tagging_tensors']} tagging tensors"
        + (
            f", {layout['captioning_tensors_ignored']} captioning tensors ignored"
            if layout["captioning_tensors_ignored"]
            else ""
        )
        + (
            f", {layout['stored_buffers_matched']} stored buffers equal to the computed ones"
            if layout["stored_buffers_matched"]
            else ""
        )
    )
    return {
        "checkpoint": _file_entry(path, sha256),
        "weights_only_file": converted,
        "verification": {"ok": True, "utc": _utc(), "checks": steps, "layout": layout},
    }


# --------------------------------------------------------------------------- operations


def _files_entry(files: dict[str, Path]) -> dict[str, Any]:
    return {key: _file_entry(path) for key, path in files.items()}


def _base_record(spec: ModelSpec) -> dict[str, Any]:
    from tagmap import __version__

    return {
        "format": RECORD_FORMAT,
        "name": spec.name,
        "tagger": spec.tagger,
        "title": spec.title,
        "licence": spec.licence,
        "spec": spec.to_json(),
        "tagmap_version": __version__,
    }


def download(name: str, trust_checkpoint: bool = False) -> dict[str, Any]:
    """Fetch model ``name`` from its hub repository (resumable), check it, write its record."""
    import tagmap.models.hub as hub

    spec = get_spec(name)
    fix = f"run `{download_command(name)}` again"
    files = small_files(spec, fetch=True)
    try:
        previous = read_record(name)
    except InputError:
        previous = None
    fetched = hub.fetch_resumable(
        spec.source, fix=f"download it by other means and run `tagmap models add {name} FILE`"
    )
    entries = verify_checkpoint(
        spec,
        fetched.path,
        files,
        expected_size=fetched.hub_size,
        expected_sha256=spec.sha256,
        hub_etag=fetched.etag,
        sha256=fetched.sha256,
        trust_checkpoint=trust_checkpoint,
        fix=fix,
        converted_before=(previous or {}).get("weights_only_file"),
    )
    record = _base_record(spec)
    record["source"] = {
        "kind": "huggingface",
        "repo_id": spec.source.repo_id,
        "repo_type": spec.source.repo_type,
        "revision": spec.source.revision,
        "commit": fetched.commit,
        "filename": spec.source.filename,
        "endpoint": hub.endpoint(),
        "hub_etag": fetched.etag,
        "hub_size": fetched.hub_size,
        "cache_dir": str(hub.cache_dir()),
        "downloaded_utc": _utc(),
        "resumed_from_bytes": fetched.resumed_from,
        "transferred_bytes": fetched.transferred,
        "from_cache": fetched.from_cache,
    }
    record.update(entries)
    record["files"] = _files_entry(files)
    write_record(name, record)
    return record


def add(name: str, file: str | Path, trust_checkpoint: bool = False) -> dict[str, Any]:
    """Register a file downloaded by other means (air-gapped machines), with the same checks."""
    spec = get_spec(name)
    path = Path(file).expanduser().resolve()
    fix = (
        f"copy the complete file again (it is {spec.size_note} from {spec.source.web_url()}), or run "
        f"`{download_command(name)}`"
    )
    files = small_files(
        spec, fetch=spec.model_config is not None or any(ref.repo_file for ref in (spec.tag_list, spec.thresholds))
    )
    entries = verify_checkpoint(
        spec,
        path,
        files,
        expected_size=None,
        expected_sha256=spec.sha256,
        hub_etag=None,
        sha256=None,
        trust_checkpoint=trust_checkpoint,
        fix=fix,
    )
    record = _base_record(spec)
    record["source"] = {
        "kind": "file",
        "added_from": str(path),
        "added_utc": _utc(),
        "upstream": {
            "repo_id": spec.source.repo_id,
            "repo_type": spec.source.repo_type,
            "filename": spec.source.filename,
        },
    }
    record.update(entries)
    record["files"] = _files_entry(files)
    write_record(name, record)
    return record


def verify(name: str, trust_checkpoint: bool = False) -> dict[str, Any]:
    """Re-run every check of a registered model; the record keeps the result (also a failure)."""
    spec = get_spec(name)
    record = read_record(name)
    if record is None:
        raise InputError(
            f"model {name} is not registered: run `{download_command(name)}` (or `tagmap models add {name} FILE`)"
        )
    source = record.get("source", {})
    checkpoint = Path(record.get("checkpoint", {}).get("path", ""))
    fix = (
        f"run `{download_command(name)}`"
        if source.get("kind") == "huggingface"
        else f"copy the complete file again and run `tagmap models add {name} FILE`"
    )
    try:
        files = small_files(spec, fetch=False, record=record)
        entries = verify_checkpoint(
            spec,
            checkpoint,
            files,
            expected_size=source.get("hub_size") or record.get("checkpoint", {}).get("bytes"),
            expected_sha256=record.get("checkpoint", {}).get("sha256"),
            hub_etag=source.get("hub_etag"),
            sha256=None,
            trust_checkpoint=trust_checkpoint,
            fix=fix,
            converted_before=record.get("weights_only_file"),
        )
    except TagmapError as exc:
        record["verification"] = {"ok": False, "utc": _utc(), "error": str(exc)}
        write_record(name, record)
        raise
    record.update(entries)
    record["files"] = _files_entry(files)
    write_record(name, record)
    return record


@dataclass
class ResolvedModel:
    """What a RAM tagger needs to load a registered model, and what the manifest records."""

    name: str
    checkpoint: Path
    tag_list: Path
    thresholds: Path
    model_config: Path | None
    info: dict[str, Any]


def resolve(name: str | None, tagger: str) -> ResolvedModel:
    """The files of registered model ``name`` (default: the tagger's) for tagger ``tagger``.

    Cheap: the checkpoint's size and mtime must be those recorded at verification (no re-hash);
    the small files are re-hashed. Missing -> one line naming the download command.
    """
    name = name or DEFAULT_MODELS.get(tagger)
    if name is None:
        raise InputError(f"the {tagger} tagger has no default model; pass --tagger-model NAME")
    spec = get_spec(name)
    if spec.tagger != tagger:
        raise InputError(f"model {name} runs with --tagger {spec.tagger}, not {tagger}; use --tagger {spec.tagger}")
    record = read_record(name)
    if record is None:
        raise InputError(
            f"model {name} is not downloaded: run `{download_command(name)}` "
            f"(or `tagmap models add {name} FILE`, or give the checkpoint's path: --tagger-checkpoint, `tagmap tag "
            "--checkpoint`)"
        )
    verification = record.get("verification", {})
    if not verification.get("ok"):
        raise InputError(
            f"model {name} failed verification ({verification.get('error', 'unknown reason')}); "
            f"fix it and run `tagmap models verify {name}`"
        )
    entry = record.get("weights_only_file") or record.get("checkpoint") or {}
    path = Path(entry.get("path", ""))
    if not path.is_file():
        raise InputError(
            f"{path}: the checkpoint of model {name} is gone; run `{download_command(name)}` "
            f"(or `tagmap models add {name} FILE`)"
        )
    stat = path.stat()
    if stat.st_size != entry.get("bytes") or stat.st_mtime_ns != entry.get("mtime_ns"):
        raise InputError(
            f"{path}: the checkpoint of model {name} changed since it was verified; run `tagmap models verify {name}`"
        )
    files = small_files(spec, fetch=False, record=record)
    source = {
        k: v
        for k, v in record.get("source", {}).items()
        if k in ("kind", "repo_id", "repo_type", "revision", "commit", "filename", "endpoint", "added_from")
    }
    info = {
        "name": name,
        "sha256": record.get("checkpoint", {}).get("sha256"),
        "bytes": record.get("checkpoint", {}).get("bytes"),
        "source": source,
        "record": str(record_path(name)),
        "verified_utc": verification.get("utc"),
    }
    if record.get("weights_only_file"):
        info["weights_only_sha256"] = record["weights_only_file"].get("sha256")
    return ResolvedModel(
        name=name,
        checkpoint=path,
        tag_list=files["tag_list"],
        thresholds=files["thresholds"],
        model_config=files.get("model_config"),
        info=info,
    )


def status(spec: ModelSpec) -> tuple[str, dict | None]:
    """``present`` / ``not downloaded`` / ``failed verification`` / ``changed`` / ``missing file``."""
    try:
        record = read_record(spec.name)
    except InputError:
        return "unreadable record", None
    if record is None:
        return "not downloaded", None
    if not record.get("verification", {}).get("ok"):
        return "failed verification", record
    entry = record.get("weights_only_file") or record.get("checkpoint") or {}
    path = Path(entry.get("path", ""))
    if not path.is_file():
        return "missing file", record
    stat = path.stat()
    if stat.st_size != entry.get("bytes") or stat.st_mtime_ns != entry.get("mtime_ns"):
        return "changed since verified", record
    return "present", record


def list_rows(default_tagger_row: Callable[[], dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """One row per known model (JSON for `tagmap models list --json`)."""
    rows = []
    if default_tagger_row is not None:
        rows.append(default_tagger_row())
    for spec in all_specs().values():
        state, record = status(spec)
        row = {
            "name": spec.name,
            "tagger": spec.tagger,
            "title": spec.title,
            "licence": spec.licence,
            "source": spec.source.web_url(),
            "size": spec.size_note,
            "status": state,
            "default_for": [t for t, n in DEFAULT_MODELS.items() if n == spec.name],
            "builtin": spec.builtin,
        }
        if record is not None:
            checkpoint = record.get("checkpoint", {})
            row.update(
                path=(record.get("weights_only_file") or checkpoint).get("path"),
                bytes=checkpoint.get("bytes"),
                sha256=checkpoint.get("sha256"),
                size=checks.human_size(int(checkpoint.get("bytes") or 0)),
            )
        rows.append(row)
    return rows
