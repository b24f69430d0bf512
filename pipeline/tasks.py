"""The pipeline's stage tasks: each a few lines wiring its parameters to ``tagmap.stages``.

A stage task declares the parameters of its own stage and of every stage upstream of it
(``pipeline.params.stage_parameters``), requires its upstream tasks with ``self.clone``, and runs
its stage through ``tagmap.stages.runner.run_stage``: the same folders and hashes as
``tagmap.driver.build_map``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import luigi

from pipeline.params import options_from_task, stage_parameters
from pipeline.reporting import ReportError, short_task_str
from tagmap.errors import TagmapError
from tagmap.mapdir import buildlock, workspace
from tagmap.stages import STAGES, UPSTREAM, stage_hashes, stage_module, upstream_closure
from tagmap.stages.runner import run_stage

STAGE_TASKS: dict[str, type[StageTask]] = {}


class SceneTask(luigi.Task):
    """The scene folder and the map directory of one scene."""

    task_namespace = "tagmap"

    scene_dir = luigi.Parameter(
        description="scene folder (images, RGB-D sequence, COLMAP model, transforms.json or a label-carrying "
        "scene folder)"
    )
    out_dir = luigi.Parameter(description="map directory to write (final artifacts) with stage folders under stages/")
    # the run hash of the BuildTagMap that scheduled this task: its identity in OUT's build lock
    # (not significant: the same task of the same build on two luigid workers is one task)
    build_run = luigi.Parameter(default="", significant=False, visibility=luigi.parameter.ParameterVisibility.PRIVATE)

    def __repr__(self) -> str:
        """A short line in Luigi's log: the scene, OUT and this task's own non-default options
        (``pipeline.reporting.short_task_str``); the task id is unchanged."""
        stage = getattr(self, "stage", None)
        return short_task_str(self, (stage,) if stage else STAGES)

    def lock_owner(self) -> buildlock.Owner:
        """This build's owner in OUT's lock: the luigi worker process (a task may run in a child
        process of it) and its scheduler (``local`` or the luigid URL: workers of one luigid
        building the same configuration share the lock)."""
        import multiprocessing

        reporter = getattr(getattr(self, "set_status_message", None), "__self__", None)
        url = getattr(getattr(reporter, "_scheduler", None), "_url", None)
        parent = multiprocessing.parent_process()
        return buildlock.Owner.this_process(f"luigid {url}" if url else buildlock.LOCAL, parent.pid if parent else None)

    def stage_options(self, stages: tuple[str, ...]) -> dict[str, Any]:
        """Per stage, its options object built from this task's parameters (or the error)."""
        return {s: options_from_task(self, s) for s in stages}

    def options_error(self, stages: tuple[str, ...]) -> ReportError | None:
        """A task that fails with the first bad option of ``stages``, so that nothing runs
        before a value that would fail later is fixed; None when every option is valid."""
        for opts in self.stage_options(stages).values():
            if isinstance(opts, TagmapError):
                return ReportError(message=str(opts), scene_dir=self.scene_dir, out_dir=self.out_dir)
        return None

    def on_failure(self, exception: BaseException) -> str:
        """One clear line for errors users can act on; a traceback otherwise."""
        if isinstance(exception, TagmapError):
            return f"{type(exception).__name__}: {exception}"
        return super().on_failure(exception)


class StageTarget(luigi.Target):
    """A stage folder; it exists when complete (its stage.json is written last, then renamed)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def exists(self) -> bool:
        return workspace.stage_complete(self.path)


class StageTask(SceneTask):
    """One stage: ``stage`` names it; everything else follows from ``tagmap.stages``."""

    stage: ClassVar[str]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        STAGE_TASKS.setdefault(cls.stage, cls)  # the first class of a stage; later ones are old names

    def requires(self) -> dict[str, luigi.Task]:
        error = self.options_error(upstream_closure(self.stage))
        if error is not None:
            return {"options": error}
        return {u: self.clone(STAGE_TASKS[u]) for u in UPSTREAM[self.stage]}

    @property
    def stage_hashes(self) -> dict[str, str]:
        """This stage's hash and those of its upstream stages (the scene's fingerprint is cached
        on file names, sizes and times, so an edited scene changes them)."""
        return stage_hashes(self.scene_dir, self.stage_options(upstream_closure(self.stage)), (self.stage,))

    @property
    def stage_hash(self) -> str:
        return self.stage_hashes[self.stage]

    @property
    def stage_path(self) -> Path:
        return workspace.stage_dir(self.out_dir, self.stage, self.stage_hash)

    def output(self) -> StageTarget:
        return StageTarget(self.stage_path)

    def run(self) -> None:
        options = options_from_task(self, self.stage)
        if isinstance(options, TagmapError):
            raise options
        hashes = self.stage_hashes
        run, owner = self.build_run or f"{self.stage}-{hashes[self.stage]}", self.lock_owner()
        if self.stage == "ingest":
            workspace.prepare_out_dir(self.out_dir, self.scene_dir, run, owner)
        else:
            buildlock.acquire(workspace.check_writable_out_dir(self.out_dir), run, owner)
        buildlock.release_at_exit(self.out_dir, owner)
        self.set_status_message(f"{self.stage}: running ({hashes[self.stage]})")
        inputs = {u: stage_module(u).read(target.path) for u, target in self.input().items()}
        run_stage(
            self.out_dir,
            self.scene_dir,
            self.stage,
            hashes[self.stage],
            options,
            {u: hashes[u] for u in UPSTREAM[self.stage]},
            inputs,
            note=self._note,
            progress=self._progress,
        )
        self.set_progress_percentage(100)
        self.set_status_message(f"{self.stage}: done")

    def _note(self, message: str) -> None:
        self.set_status_message(f"{self.stage}: {message}")
        print(f"tagmap: {message}", flush=True)

    def _progress(self, done: int, total: int, message: str) -> None:
        """Forward library progress to the central scheduler's UI."""
        self.set_status_message(f"{self.stage}: {message}")
        self.set_progress_percentage(int(100 * done / max(total, 1)))


class Ingest(StageTask, stage_parameters("ingest")):
    """Stage 1: detect the input format, read frames, poses, intrinsics, depth paths (``frames.json``).
    Its hash covers the input fingerprint, so an edited scene re-ingests and everything rebuilds."""

    stage = "ingest"


class Poses(StageTask, stage_parameters("poses")):
    """Stage 2: the input's poses (SfM skipped, and the log says so) or SfM with a metric scale."""

    stage = "poses"


class Keyframes(StageTask, stage_parameters("keyframes")):
    """Stage 2b: the frames that add views (``keyframes.json``); later stages see only these."""

    stage = "keyframes"


class Mesh(StageTask, stage_parameters("mesh")):
    """Stage 3: ``mesh.ply`` in the metric world frame; an empty mesh fails the stage."""

    stage = "mesh"


class Depth(StageTask, stage_parameters("depth")):
    """Stage 4: depth mean / median / p80 (sensor, mesh raycast or SfM points), far planes, kept flags."""

    stage = "depth"


class DepthFilter(Depth):
    """Stage 4 under its name before issue 19 (``luigi --module pipeline tagmap.DepthFilter``); the
    DAG runs :class:`Depth`, whose folder and outputs are the same."""


class Tagging(StageTask, stage_parameters("tagging")):
    """Stage 5: tag every kept viewpoint, one chunk file per batch in ``stages/tagging-<hash>.partial/``.

    ``resources = {"gpu": 1}``: with ``[resources] gpu: 1`` in luigi.cfg (or on luigid) at most
    one tagging task runs at a time per GPU, however many workers there are. When Luigi schedules
    it (before the stages it needs run), its child process is started, so that torch loads while
    they run (``tagmap.stages.process.prewarm``).
    """

    stage = "tagging"
    resources = {"gpu": 1}

    def requires(self) -> dict[str, luigi.Task]:
        deps = super().requires()
        options = options_from_task(self, "tagging")
        if "options" not in deps and not isinstance(options, TagmapError) and not self.complete():
            from tagmap.stages import process
            from tagmap.stages.tagging import needs_torch

            if needs_torch(options, scene_dir=self.scene_dir):
                process.prewarm("tagging")
        return deps


class Export(StageTask, stage_parameters("export")):
    """Stage 6: join the filtered viewpoints and the tag rows into the map's Parquet files."""

    stage = "export"


class PoseGraph(StageTask, stage_parameters("pose_graph")):
    """Stage 7: nodes at kept camera centres, edges within ``graph_radius_m`` that miss the mesh.
    It reads the depth stage (kept flags), not the tags, so re-tagging does not rebuild it."""

    stage = "pose_graph"


class Proposals(StageTask, stage_parameters("proposals")):
    """Stage 8: ``proposals.parquet``, voxel voting + DBSCAN for every tag of the map in one call."""

    stage = "proposals"
