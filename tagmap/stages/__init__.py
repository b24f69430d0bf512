"""The pipeline's stages as plain Python: one module per stage, run in order by ``tagmap.driver``
or by the Luigi tasks of ``pipeline`` (which only wire parameters and targets to them).

Every stage module ``tagmap.stages.<stage>`` has the same shape (in the manner of hloc's
``main(conf, ...) -> Path``):

- ``UPSTREAM``: the stages whose outputs it reads (the DAG is :data:`UPSTREAM` below);
- ``Outputs``: a frozen dataclass (a :class:`StageOutputs`) of the paths it wrote, each field
  declared with :func:`stage_file` (the module owns its file names), with loaders
  (``Outputs.frames()``, ``.viewpoints()``, ...) and the ``summary`` recorded in ``stage.json``;
- ``run(options, inputs, out_dir, context) -> Outputs``: write the stage into ``out_dir``
  (a temporary folder that ``tagmap.mapdir.workspace`` renames to ``OUT/stages/<stage>-<hash>/``),
  reading ``inputs`` (the upstream stages' ``Outputs`` by stage name);
- ``read(stage_dir) -> Outputs``: the outputs of a finished stage folder.

A stage's hash (:func:`stage_hashes`) covers the stage name, ``STAGE_FORMAT_VERSION``, its
significant options (``Options.hash_dict``), for ingest the scene folder and its fingerprint, and
the hashes of its upstream stages: a task's identity is exactly what its output depends on.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import ModuleType
from typing import Any

from tagmap.errors import TagmapError

STAGES = ("ingest", "poses", "keyframes", "mesh", "depth", "tagging", "export", "pose_graph", "proposals")
UPSTREAM: dict[str, tuple[str, ...]] = {
    "ingest": (),
    "poses": ("ingest",),
    "keyframes": ("ingest", "poses"),  # the frames every later stage sees
    "mesh": ("ingest", "poses", "keyframes"),
    "depth": ("ingest", "poses", "mesh", "keyframes"),
    "tagging": ("ingest", "depth"),
    "export": ("depth", "tagging"),
    "pose_graph": ("depth", "mesh"),  # the kept views and the mesh, not the tags: re-tagging keeps it
    "proposals": ("export",),
}


def upstream_closure(stage: str) -> tuple[str, ...]:
    """``stage`` and every stage it depends on, transitively, in pipeline order."""
    todo, seen = [stage], {stage}
    while todo:
        for u in UPSTREAM[todo.pop()]:
            if u not in seen:
                seen.add(u)
                todo.append(u)
    return tuple(s for s in STAGES if s in seen)


def stage_module(stage: str) -> ModuleType:
    if stage not in UPSTREAM:
        raise KeyError(f"unknown stage {stage!r}")
    return importlib.import_module(f"tagmap.stages.{stage}")


def stage_file(name: str) -> Any:
    """A field of a stage's ``Outputs``: the path of the file ``name`` in the stage folder."""
    return field(metadata={"stage_file": name})


@dataclass(frozen=True)
class StageOutputs:
    """Base of the stage modules' ``Outputs``: the stage folder, the files of the fields declared
    with :func:`stage_file`, and the summary the stage recorded (``stage.json``'s ``result``)."""

    stage_dir: Path
    summary: dict[str, Any] = field(default_factory=dict, compare=False, kw_only=True)

    @classmethod
    def at(cls, stage_dir: str | os.PathLike, summary: dict[str, Any] | None = None) -> Any:
        """The outputs of the folder ``stage_dir`` (``summary``: read from its ``stage.json``)."""
        d = Path(stage_dir)
        files = {f.name: d / f.metadata["stage_file"] for f in fields(cls) if "stage_file" in f.metadata}
        return cls(d, **files, summary=recorded_summary(d) if summary is None else summary)

    def record(self) -> dict[str, Any]:
        """The stage's own JSON record (the ``record_json`` file), for stages that write one."""
        import json

        return json.loads(Path(getattr(self, "record_json")).read_text())  # noqa: B009


Note = Callable[..., None]  # note(message, **fields): the build log and the user
Progress = Callable[[int, int, str], None]


@dataclass
class StageContext:
    """What a stage's ``run`` may use besides its options and inputs.

    scene_dir: the scene folder; final_dir: the name the stage folder gets when complete (paths
    recorded inside outputs point there); note: record a line in the build log (and show it);
    progress: ``progress(done, total, message)`` for a scheduler's UI.
    """

    scene_dir: Path
    final_dir: Path
    note: Note = field(default=lambda message, **fields: None)
    progress: Progress | None = None

    @property
    def partial_dir(self) -> Path:
        """Work that survives a kill (tagging's chunk files): ``<stage folder>.partial``."""
        return self.final_dir.parent / f"{self.final_dir.name}.partial"


def recorded_summary(stage_dir: str | Path) -> dict[str, Any]:
    """The ``result`` a finished stage recorded in its ``stage.json`` (empty when there is none)."""
    import json

    from tagmap.mapdir.workspace import STAGE_RECORD

    p = Path(stage_dir) / STAGE_RECORD
    return json.loads(p.read_text()).get("result", {}) if p.is_file() else {}


def hash_values(stage: str, options: Any, scene_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """What a stage's own hash covers: its significant options, and for ingest the scene folder
    and its input fingerprint (an edited scene re-ingests, so everything downstream rebuilds)."""
    values = dict(options.hash_dict())
    if stage == "ingest":
        from tagmap.mapdir.hashing import fingerprint_inputs

        scene = Path(scene_dir or ".").resolve()
        values["scene_dir"] = str(scene)
        try:
            values["fingerprint"] = fingerprint_inputs(scene)["sha256"]
        except TagmapError as exc:  # reported when the stage runs, with the clear message
            values["fingerprint_error"] = str(exc)
    return values


def stage_hashes(
    scene_dir: str | os.PathLike, options: Mapping[str, Any], stages: tuple[str, ...] = STAGES
) -> dict[str, str]:
    """The hash of each of ``stages`` and of every stage they depend on.

    ``options``: per stage name, its options object, or a ``TagmapError`` when the options could
    not be built (the hash then covers the error; the stage reports it when it runs).
    """
    from tagmap.mapdir.hashing import config_hash

    hashes: dict[str, str] = {}
    needed = {s for st in stages for s in upstream_closure(st)}
    for stage in STAGES:
        if stage not in needed:
            continue
        opts = options[stage]
        values = {"options_error": str(opts)} if isinstance(opts, Exception) else hash_values(stage, opts, scene_dir)
        hashes[stage] = config_hash(stage, values, {u: hashes[u] for u in UPSTREAM[stage]})
    return hashes


def run_hash(hashes: Mapping[str, str]) -> str:
    """The hash of a whole build: what ``build-status.json`` says is published."""
    from tagmap.mapdir.hashing import config_hash

    return config_hash("build", {}, {s: hashes[s] for s in STAGES})
