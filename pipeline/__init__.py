"""The tagmap batch pipeline (Luigi): scene folder -> map directory.

One scene::

    luigi --module pipeline BuildTagMap --scene-dir SCENE --out-dir OUT [--tagger NAME] --local-scheduler

runs the stages ingest -> poses (SfM, or skipped when the input has poses) -> keyframes -> mesh ->
depth filter -> tagging -> export -> pose graph -> proposals, each one task with one atomic folder
``OUT/stages/<stage>-<hash>/``, then publishes the final artifacts with fixed names in OUT
(``viewpoints.parquet``, ``tags.parquet``, ``proposals.parquet``, ``pose_graph_nodes.parquet``,
``pose_graph_edges.parquet``, ``mesh.ply``, ``sparse/`` when SfM ran, ``manifest.json``). The
first run ends with Luigi's summary::

    ===== Luigi Execution Summary =====
    Scheduled 10 tasks of which:
    * 10 ran successfully:
        - 1 BuildTagMap(...)
        - 1 tagmap.Depth(...)
        ...
    This progress looks :) because there were no failed tasks or missing dependencies

and a re-run of the finished scene does nothing (``* 1 complete ones were encountered`` /
``Did not run any tasks``) in seconds. A changed parameter rebuilds only the stages it affects.

Many scenes (one failed scene does not stop the others; a per-scene summary at the end, and a
non-zero exit when any failed)::

    luigi --module pipeline BuildTagMaps --scenes-file scenes.txt --out-root MAPS --local-scheduler
    luigi --module pipeline BuildTagMaps --scenes-glob 'data/*/' --out-root MAPS --workers 2 --local-scheduler

    tagmap BuildTagMaps: 3 scenes, 2 built, 1 failed
      ok      /data/a -> MAPS/a
      ok      /data/b -> MAPS/b
      FAILED  /data/c -> MAPS/c: InputError: /data/c: scene folder is empty; ...

Several machines: start ``luigid --port 8082`` on one and run the same command without
``--local-scheduler`` (``--scheduler-host HOST``) on each; every task runs exactly once. Exit codes
come from ``[retcode]`` in luigi.cfg (a failure exits non-zero). Every parameter: luigi.cfg and
docs/pipeline.md (both generated from ``tagmap/stages/options.py``).

The package: ``pipeline.tasks`` (one small task per stage), ``pipeline.params`` (the Luigi
parameters, generated from the options classes), ``pipeline.reporting`` (one-line errors); the
work itself is ``tagmap.stages`` / ``tagmap.mapdir``, which ``tagmap.driver.build_map`` runs
without Luigi into the same folders.
"""

from __future__ import annotations

import atexit
import glob
import hashlib
import os
import sys
from pathlib import Path

import luigi

from pipeline.params import stage_parameters
from pipeline.reporting import ReportError, install_error_reporting, short_task_str
from pipeline.tasks import (
    STAGE_TASKS,
    Depth,
    DepthFilter,
    Export,
    Ingest,
    Keyframes,
    Mesh,
    PoseGraph,
    Poses,
    Proposals,
    SceneTask,
    Tagging,
)
from tagmap.errors import TagmapError
from tagmap.mapdir import publish, workspace
from tagmap.stages import STAGES, run_hash, stage_hashes, stage_module
from tagmap.stages.options import STAGE_OPTIONS

__all__ = [
    "BuildTagMap",
    "BuildTagMaps",
    "Ingest",
    "Poses",
    "Keyframes",
    "Mesh",
    "Depth",
    "DepthFilter",
    "Tagging",
    "Export",
    "PoseGraph",
    "Proposals",
]

DEFAULT_CONFIG = Path(__file__).resolve().parent / "luigi.cfg"


def _use_default_config() -> None:
    """Read the pipeline's luigi.cfg when the caller has none of their own (any working folder)."""
    if os.environ.get("LUIGI_CONFIG_PATH") or Path("luigi.cfg").exists() or not DEFAULT_CONFIG.exists():
        return
    luigi.configuration.add_config_path(str(DEFAULT_CONFIG))


def _no_command_lock() -> None:
    """Luigi's own lock (one copy of a command line per machine) exits 0 at once, having built
    nothing, when the command runs already; OUT's build lock replaces it (a second build of a
    running OUT fails naming pid@host). A config that sets ``[core] no_lock`` keeps its value."""
    config = luigi.configuration.get_config()
    try:
        if not config.has_option("core", "no_lock"):
            if not config.has_section("core"):
                config.add_section("core")
            config.set("core", "no_lock", "true")
    except (AttributeError, TypeError, ValueError):  # another config parser (TOML): its own settings
        pass


_use_default_config()
_no_command_lock()
install_error_reporting()


class PublishedTarget(luigi.Target):
    """OUT holds the final artifacts of exactly this configuration (``build-status.json``)."""

    def __init__(self, out_dir: str, run_hash: str) -> None:
        self.out_dir = Path(out_dir)
        self.run_hash = run_hash

    def exists(self) -> bool:
        return publish.is_published(self.out_dir, self.run_hash)


class BuildTagMap(SceneTask, stage_parameters()):
    """Build the map directory of one scene (all nine stages, then publish)."""

    task_namespace = ""

    def requires(self) -> dict[str, luigi.Task]:
        error = self.options_error(STAGES)
        if error is not None:
            return {"options": error}
        return {stage: self.clone(STAGE_TASKS[stage], build_run=self.run_hash) for stage in STAGES}

    @property
    def stage_hashes(self) -> dict[str, str]:
        return stage_hashes(self.scene_dir, self.stage_options(STAGES))

    @property
    def run_hash(self) -> str:
        return run_hash(self.stage_hashes)

    def output(self) -> PublishedTarget:
        return PublishedTarget(self.out_dir, self.run_hash)

    def run(self) -> None:
        self.set_status_message("publishing the map")
        outputs = {stage: stage_module(stage).read(target.path) for stage, target in self.input().items()}
        options = {}
        for stage, opts in self.stage_options(tuple(STAGE_OPTIONS)).items():
            if isinstance(opts, TagmapError):
                raise opts
            options[stage] = opts.to_dict()
        hashes = self.stage_hashes
        owner = self.lock_owner()
        publish.publish_map(self.out_dir, self.scene_dir, outputs, options, hashes, run_hash(hashes), owner=owner)
        self.set_status_message("done")


def scene_out_name(scene_dir: str, taken: set[str]) -> str:
    """The scene's folder name, made unique with a short hash of its path when needed."""
    path = Path(scene_dir).resolve()
    name = path.name or "scene"
    if name in taken:
        name = f"{name}-{hashlib.sha256(str(path).encode()).hexdigest()[:6]}"
    taken.add(name)
    return name


class BuildTagMaps(luigi.WrapperTask, stage_parameters()):
    """Build many scenes: ``--scenes-file`` (one folder per line, # comments) or ``--scenes-glob``.

    Each scene's map goes to ``OUT_ROOT/<scene folder name>``. A failed scene does not stop the
    others; the per-scene summary is printed at the end and the exit is non-zero if any failed.
    """

    task_namespace = ""

    scenes_file = luigi.OptionalStrParameter(default=None, description="text file, one scene folder per line")
    scenes_glob = luigi.OptionalStrParameter(default=None, description="glob pattern of scene folders")
    out_root = luigi.Parameter(description="folder for the map directories, one per scene")

    def __repr__(self) -> str:
        return short_task_str(self, STAGES)  # short log lines, as the scene tasks'

    def scene_dirs(self) -> list[str]:
        from tagmap.errors import InputError

        scenes: list[str] = []
        if self.scenes_file:
            p = Path(self.scenes_file)
            if not p.is_file():
                raise InputError(f"{p}: scenes file not found; pass a text file with one scene folder per line")
            base = p.resolve().parent
            for line in p.read_text().splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    scenes.append(str((base / line).resolve()) if not os.path.isabs(line) else line)
        if self.scenes_glob:
            scenes.extend(sorted(str(Path(s).resolve()) for s in glob.glob(self.scenes_glob) if Path(s).is_dir()))
        if not scenes:
            raise InputError(
                "BuildTagMaps: no scenes; pass --scenes-file FILE or --scenes-glob PATTERN that names scene folders"
            )
        return list(dict.fromkeys(scenes))

    def scene_tasks(self) -> list[BuildTagMap]:
        taken: set[str] = set()
        return [
            self.clone(BuildTagMap, scene_dir=s, out_dir=str(Path(self.out_root) / scene_out_name(s, taken)))
            for s in self.scene_dirs()
        ]

    def requires(self) -> list[luigi.Task]:
        try:
            tasks = self.scene_tasks()
        except TagmapError as exc:  # reported like any failed task: one line, non-zero exit
            return [ReportError(message=str(exc))]
        _register_summary(self, tasks)
        return tasks


_SUMMARIES: dict[str, list[tuple[str, str]]] = {}


def _register_summary(wrapper: BuildTagMaps, tasks: list[BuildTagMap]) -> None:
    if not _SUMMARIES:
        atexit.register(_print_summaries)
    _SUMMARIES[wrapper.task_id] = [(t.scene_dir, t.out_dir) for t in tasks]


def scenes_summary(scenes: list[tuple[str, str]]) -> tuple[str, int]:
    """The per-scene summary text and the number of scenes that did not build."""
    lines, n_ok = [], 0
    for scene_dir, out_dir in scenes:
        status = workspace.read_build_status(out_dir) or {}
        if status.get("status") == "ok" and status.get("scene_dir") == str(Path(scene_dir).resolve()):
            n_ok += 1
            lines.append(f"  ok      {scene_dir} -> {out_dir}")
        else:
            lines.append(f"  FAILED  {scene_dir} -> {out_dir}: {status.get('message') or 'not built'}")
    n_failed = len(scenes) - n_ok
    head = f"tagmap BuildTagMaps: {len(scenes)} scenes, {n_ok} built, {n_failed} failed"
    return "\n".join([head, *lines]), n_failed


def _print_summaries() -> None:
    for scenes in _SUMMARIES.values():
        text, _ = scenes_summary(scenes)
        print(text, file=sys.stderr, flush=True)
