"""What tagmap knows about each downloadable model: where it comes from and what it needs.

Two models are built in: ``ram_plus_swin_large_14m`` (RAM++, the default of ``--tagger
ram_plus``) and ``ram_swin_large_14m`` (RAM, the paper's tagger, default of ``--tagger ram``).
Their checkpoints are fetched from where upstream's README points; their tag list and thresholds
are Apache-2.0 data shipped in ``data/ram/`` and pinned here by sha256. Neither has a model
config: the expected architecture (and so the exact tensor layout a checkpoint must have) is the
official full-size one, fixed in code (``RamArchitecture.full_size``).

More models can be described by JSON files in ``<models folder>/specs/*.json`` (a fine-tuned
RAM++ on a private repository or a mirror, or the tiny reference models in the tests). Such a
spec may carry its own model config and files from its repository; it can never take a built-in
name, so it cannot change what the built-in models are checked against.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tagmap import resources
from tagmap.errors import InputError
from tagmap.resources import RAM_TAG_LIST_SHA256, RAM_THRESHOLDS_SHA256, data_dir

REPO_DATA = data_dir()
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")
TAGGERS = ("ram", "ram_plus")
REPO_TYPES = ("model", "space", "dataset")


@dataclass(frozen=True)
class FileRef:
    """A small file a model needs besides its checkpoint.

    Exactly one of ``data`` (a path under the project's ``data/`` folder) or ``repo_file`` (a file
    of the model's own hub repository, same revision) is set; ``sha256`` pins its content.
    """

    sha256: str
    data: str | None = None
    repo_file: str | None = None

    def __post_init__(self) -> None:
        if (self.data is None) == (self.repo_file is None):
            raise ValueError("a FileRef names exactly one of data / repo_file")
        if not re.fullmatch(r"[0-9a-f]{64}", self.sha256 or ""):
            raise ValueError(f"sha256 must be 64 lowercase hex digits, got {self.sha256!r}")

    @property
    def label(self) -> str:
        return f"data/{self.data}" if self.data else f"repository file {self.repo_file}"


@dataclass(frozen=True)
class HubSource:
    """A file of a Hugging Face Hub repository (model, space or dataset) at a revision."""

    repo_id: str
    filename: str
    repo_type: str = "model"
    revision: str = "main"

    def web_url(self, endpoint: str = "https://huggingface.co") -> str:
        prefix = {"model": "", "space": "spaces/", "dataset": "datasets/"}[self.repo_type]
        return f"{endpoint.rstrip('/')}/{prefix}{self.repo_id}/blob/{self.revision}/{self.filename}"


@dataclass(frozen=True)
class ModelSpec:
    """One model ``tagmap models`` can download, add and verify."""

    name: str
    tagger: str  # the tagger that runs it: "ram" or "ram_plus"
    title: str
    source: HubSource
    tag_list: FileRef
    thresholds: FileRef
    licence: str
    size_note: str  # what upstream says about the file size (shown before a download)
    model_config: FileRef | None = None  # None: the official full-size architecture, exact layout
    sha256: str | None = None  # the checkpoint's sha256 where it is known in advance
    builtin: bool = True
    spec_file: str | None = None  # where a user spec was read from
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def full_size(self) -> bool:
        return self.model_config is None

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("extra")
        return out


RAM_TAG_LIST = FileRef(sha256=RAM_TAG_LIST_SHA256, data=resources.RAM_TAG_LIST)
RAM_THRESHOLDS = FileRef(sha256=RAM_THRESHOLDS_SHA256, data=resources.RAM_THRESHOLDS)

BUILTIN_SPECS: dict[str, ModelSpec] = {
    spec.name: spec
    for spec in (
        ModelSpec(
            name="ram_plus_swin_large_14m",
            tagger="ram_plus",
            title="RAM++ (Recognize Anything Plus), Swin-L 384 px, 4585 tags",
            source=HubSource(repo_id="xinyu1205/recognize-anything-plus-model", filename="ram_plus_swin_large_14m.pth"),
            tag_list=RAM_TAG_LIST,
            thresholds=RAM_THRESHOLDS,
            licence="Apache-2.0 (recognize-anything)",
            size_note="about 3.0 GB",
        ),
        ModelSpec(
            name="ram_swin_large_14m",
            tagger="ram",
            title="RAM (Recognize Anything, the paper's tagger), Swin-L 384 px, 4585 tags",
            source=HubSource(
                repo_id="xinyu1205/Recognize_Anything-Tag2Text", filename="ram_swin_large_14m.pth", repo_type="space"
            ),
            tag_list=RAM_TAG_LIST,
            thresholds=RAM_THRESHOLDS,
            licence="Apache-2.0 (recognize-anything)",
            size_note="about 5.6 GB",
        ),
    )
}

# the model a tagger uses when --tagger-model does not name one
DEFAULT_MODELS = {"ram_plus": "ram_plus_swin_large_14m", "ram": "ram_swin_large_14m"}


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _file_ref(value: Any, where: str) -> FileRef:
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected an object with 'sha256' and 'repo_file' (or 'data')")
    try:
        return FileRef(sha256=str(value.get("sha256", "")), data=value.get("data"), repo_file=value.get("repo_file"))
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None


def spec_from_json(data: dict[str, Any], path: str | Path) -> ModelSpec:
    """A user model spec from its JSON object (``<models folder>/specs/NAME.json``)."""
    where = str(path)
    try:
        name = str(data["name"])
        tagger = str(data["tagger"])
        source = data["source"]
        tag_list = _file_ref(data["tag_list"], f"{where}: tag_list")
        thresholds = _file_ref(data["thresholds"], f"{where}: thresholds")
    except KeyError as exc:
        raise InputError(
            f"{where}: model spec lacks {exc.args[0]!r} (needs name, tagger, source, tag_list, thresholds)"
        ) from None
    if not NAME_PATTERN.match(name):
        raise InputError(f"{where}: model name {name!r} must be letters, digits, '_', '.', '-'")
    if name in BUILTIN_SPECS:
        raise InputError(f"{where}: {name!r} is a built-in model; give your spec another name")
    if tagger not in TAGGERS:
        raise InputError(f"{where}: tagger {tagger!r} must be one of {', '.join(TAGGERS)}")
    if not isinstance(source, dict) or "repo_id" not in source or "filename" not in source:
        raise InputError(f"{where}: source needs repo_id and filename (and optionally repo_type, revision)")
    repo_type = str(source.get("repo_type", "model"))
    if repo_type not in REPO_TYPES:
        raise InputError(f"{where}: source.repo_type {repo_type!r} must be one of {', '.join(REPO_TYPES)}")
    config = data.get("model_config")
    sha = data.get("sha256")
    if sha is not None and not re.fullmatch(r"[0-9a-f]{64}", str(sha)):
        raise InputError(f"{where}: sha256 must be 64 lowercase hex digits")
    return ModelSpec(
        name=name,
        tagger=tagger,
        title=str(data.get("title", name)),
        source=HubSource(
            repo_id=str(source["repo_id"]),
            filename=str(source["filename"]),
            repo_type=repo_type,
            revision=str(source.get("revision", "main")),
        ),
        tag_list=tag_list,
        thresholds=thresholds,
        licence=str(data.get("licence", "unknown")),
        size_note=str(data.get("size_note", "unknown")),
        model_config=_file_ref(config, f"{where}: model_config") if config is not None else None,
        sha256=str(sha) if sha is not None else None,
        builtin=False,
        spec_file=where,
    )


def user_specs(models_folder: Path) -> dict[str, ModelSpec]:
    """The specs in ``<models folder>/specs/*.json``, by name."""
    found: dict[str, ModelSpec] = {}
    folder = models_folder / "specs"
    if not folder.is_dir():
        return found
    for path in sorted(folder.glob("*.json")):
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: not a readable JSON model spec ({exc}); fix or remove it") from None
        if not isinstance(data, dict):
            raise InputError(f"{path}: a model spec is a JSON object")
        spec = spec_from_json(data, path)
        if spec.name in found:
            raise InputError(f"{path}: model {spec.name!r} is also described by {found[spec.name].spec_file}")
        found[spec.name] = spec
    return found
