"""Shared Luigi plumbing of the pipeline: every parameter, the stage target, the stage base task.

Every pipeline parameter lives on ``PipelineParameters`` so that any task can ``clone`` its
upstream with the same values; each stage hashes only the parameters it uses
(``STAGE_PARAMETERS``) plus its upstream stages' hashes, so its folder
``OUT/stages/<stage>-<hash>/`` changes exactly when its result could change.
The domain work is in ``tagmap.build``; these classes only wire parameters, targets and calls.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any, ClassVar

import luigi

from tagmap import build
from tagmap.errors import TagmapError

logger = logging.getLogger("luigi-interface")

# Which pipeline parameters each stage's result depends on (keys of its config hash).
STAGE_PARAMETERS: dict[str, tuple[str, ...]] = {
    "ingest": (
        "input_format",
        "depth_scale",
        "depth_max_m",
        "pose_convention",
        "intrinsics_file",
        "skip_bad_frames",
        "max_frames",
        "stride",
    ),
    "poses": (
        "poses",
        "sfm_matching",
        "sfm_camera_mode",
        "sfm_max_image_size",
        "sfm_min_registered",
        "sfm_seed",
        "scale",
        "assume_metric",
    ),
    "mesh": ("mesh_voxel_m", "mesh_depth_max_m", "mesh_poisson_depth"),
    "depth": ("depth_filter", "min_depth_m", "far_cap_m"),
    "tagging": (
        "tagger",
        "tagger_model",
        "tagger_checkpoint",
        "tagger_config",
        "tag_list",
        "thresholds",
        "tagger_device",
        "tagger_threads",
        "batch_size",
        "crop_ensemble",
        "crop_fractions",
        "labels_min_pixel_fraction",
        "labels_false_positive_rate",
        "labels_false_negative_rate",
        "labels_seed",
    ),
    "export": (),
    "pose_graph": ("graph_radius_m",),
    "proposals": (
        "voxel_size_m",
        "levels",
        "dbscan_eps_m",
        "dbscan_min_samples",
        "far_cap_m",
        "max_frustum_voxels",
        "weight_by_confidence",
        "top_k",
    ),
}

# parameters that are left out of a stage's values (and hash) while unset
HASH_NEUTRAL_WHEN_UNSET = frozenset({"tagger_model"})

EXPLICIT = luigi.BoolParameter.EXPLICIT_PARSING


class StageOptions(luigi.Task):
    """Every stage parameter of BuildTagMap (BuildTagMaps passes them to each scene); luigi.cfg
    documents each one."""

    task_namespace = "tagmap"

    # 1 ingest
    input_format = luigi.ChoiceParameter(
        default="auto",
        description="input format, detected by default",
        choices=["auto", "image_folder", "colmap", "7scenes", "nerfstudio", "scene_folder"],
    )
    depth_scale = luigi.OptionalFloatParameter(
        default=None, description="stored depth units per metre (1000 = mm PNG, 1 = metres); default: the format's"
    )
    depth_max_m = luigi.OptionalFloatParameter(
        default=None, description="depth readings beyond this many metres are invalid"
    )
    pose_convention = luigi.OptionalStrParameter(
        default=None, description="how the input stores poses (see docs/pipeline.md); default: the format's"
    )
    intrinsics_file = luigi.OptionalStrParameter(
        default=None, description="pinhole intrinsics file for an image folder"
    )
    skip_bad_frames = luigi.BoolParameter(
        default=False, description="drop unreadable frames / all-zero depth with a reason instead of stopping"
    )
    max_frames = luigi.OptionalIntParameter(default=None, description="use at most this many frames (after stride)")
    stride = luigi.IntParameter(default=1, description="use every Nth frame")

    # 2 poses
    poses = luigi.ChoiceParameter(
        default="auto",
        choices=list(build.POSE_MODES),
        description="auto: given poses when present, else SfM; sfm: ignore given poses; sfm-aligned: SfM, then a similarity fit onto the given poses",
    )
    sfm_matching = luigi.Parameter(default="auto", description="SfM matching: auto, sequential, exhaustive")
    sfm_camera_mode = luigi.Parameter(default="auto", description="SfM cameras: auto, single, per_image")
    sfm_max_image_size = luigi.IntParameter(
        default=1024, description="SfM works on images downscaled to this longest side"
    )
    sfm_min_registered = luigi.FloatParameter(
        default=0.5, description="fail when SfM registers fewer than this fraction of frames"
    )
    sfm_seed = luigi.IntParameter(default=0, description="SfM random seed")
    scale = luigi.OptionalFloatParameter(default=None, description="multiply SfM translations by this to get metres")
    assume_metric = luigi.BoolParameter(
        default=False, description="accept the SfM model as metric without depth or --scale"
    )

    # 3 mesh
    mesh_voxel_m = luigi.FloatParameter(default=0.03, description="TSDF voxel size in metres")
    mesh_depth_max_m = luigi.OptionalFloatParameter(
        default=None, description="TSDF: ignore depth beyond this many metres (default: --depth-max-m, else 5)"
    )
    mesh_poisson_depth = luigi.IntParameter(default=8, description="Poisson octree depth (no depth images)")

    # 4 depth filter
    depth_filter = luigi.BoolParameter(
        default=True, parsing=EXPLICIT, description="drop viewpoints whose mean or median depth is under --min-depth-m"
    )
    min_depth_m = luigi.FloatParameter(default=0.6, description="depth filter threshold in metres (paper: 0.6)")
    far_cap_m = luigi.FloatParameter(default=10.0, description="far plane cap in metres (far = min(p80 depth, cap))")

    # 5 tagging
    tagger = luigi.Parameter(
        default="auto",
        description="tagger name (entry point group tagmap.taggers); auto: labels for scene folders with labels, else efficientnet-lite0",
    )
    tagger_model = luigi.OptionalStrParameter(
        default=None,
        config_path=dict(section="tagger", name="model"),
        description="ram/ram_plus: a model registered with `tagmap models` (default: ram_plus_swin_large_14m / ram_swin_large_14m); --tagger-checkpoint wins",
    )
    tagger_checkpoint = luigi.OptionalStrParameter(
        default=None, config_path=dict(section="tagger", name="checkpoint"), description="RAM/RAM++ checkpoint"
    )
    tagger_config = luigi.OptionalStrParameter(
        default=None, config_path=dict(section="tagger", name="config"), description="RAM/RAM++ model config"
    )
    tag_list = luigi.OptionalStrParameter(
        default=None, config_path=dict(section="tagger", name="tag-list"), description="RAM tag list file"
    )
    thresholds = luigi.OptionalStrParameter(
        default=None, config_path=dict(section="tagger", name="thresholds"), description="RAM per-tag thresholds file"
    )
    tagger_device = luigi.Parameter(
        default="cpu", config_path=dict(section="tagger", name="device"), description="torch device of the tagger"
    )
    tagger_threads = luigi.OptionalIntParameter(
        default=None,
        config_path=dict(section="tagger", name="threads"),
        description="torch CPU threads of the tagger (default: torch's; 1 when several processes share the cores)",
    )
    batch_size = luigi.IntParameter(
        default=8,
        config_path=dict(section="tagger", name="batch-size"),
        description="images per tagging batch (= per chunk file)",
    )
    crop_ensemble = luigi.BoolParameter(
        default=True, parsing=EXPLICIT, description="keep a tag only when the full image and both crops agree"
    )
    crop_fractions = luigi.Parameter(
        default="0.05,0.10", description="crop ensemble margins (fractions of the image side), comma-separated"
    )
    labels_min_pixel_fraction = luigi.OptionalFloatParameter(
        default=None, description="labels tagger: minimum share of pixels of an instance"
    )
    labels_false_positive_rate = luigi.OptionalFloatParameter(
        default=None, description="labels tagger: simulated false positive rate"
    )
    labels_false_negative_rate = luigi.OptionalFloatParameter(
        default=None, description="labels tagger: simulated false negative rate"
    )
    labels_seed = luigi.OptionalIntParameter(default=None, description="labels tagger: noise seed")

    # 7 pose graph
    graph_radius_m = luigi.FloatParameter(
        default=2.0, description="pose graph: join viewpoints closer than this with a free line"
    )

    # 8 proposals
    voxel_size_m = luigi.FloatParameter(default=0.2, description="localization voxel size in metres")
    levels = luigi.Parameter(default="0,0.25,0.5,0.75", description="normalized vote levels, comma-separated")
    dbscan_eps_m = luigi.FloatParameter(default=0.4, description="DBSCAN eps in metres")
    dbscan_min_samples = luigi.IntParameter(default=5, description="DBSCAN min_samples")
    max_frustum_voxels = luigi.IntParameter(
        default=2_000_000, description="refuse a frustum needing more voxels than this"
    )
    weight_by_confidence = luigi.BoolParameter(default=False, description="weight votes by tag confidence")
    top_k = luigi.OptionalIntParameter(default=None, description="use only the K most confident viewpoints of a tag")

    def stage_param_values(self, stage: str) -> dict[str, Any]:
        """The parameters of one stage, as plain JSON values (lists parsed)."""
        values: dict[str, Any] = {}
        for name in STAGE_PARAMETERS[stage]:
            value = getattr(self, name)
            if name in HASH_NEUTRAL_WHEN_UNSET and value is None:
                continue  # added later: unset, it leaves the hashes of existing maps as they were
            if name in ("crop_fractions", "levels"):
                value = parse_floats(value, name)
            values[name] = value
        return values

    def all_stage_params(self) -> dict[str, dict[str, Any]]:
        return {stage: self.stage_param_values(stage) for stage in build.STAGES}


class PipelineParameters(StageOptions):
    """The stage parameters plus the scene folder and the map directory of one scene."""

    scene_dir = luigi.Parameter(
        description="scene folder (images, RGB-D sequence, COLMAP model, transforms.json or a label-carrying scene folder)"
    )
    out_dir = luigi.Parameter(description="map directory to write (final artifacts) with stage folders under stages/")


def parse_floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in str(text).replace(" ", "").split(",") if x]
    except ValueError:
        from tagmap.errors import InputError

        raise InputError(
            f"--{name.replace('_', '-')} {text!r}: expected comma-separated numbers, e.g. 0.05,0.10"
        ) from None


class StageTarget(luigi.Target):
    """A stage folder; it exists when complete (its stage.json is written last, then renamed)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def exists(self) -> bool:
        return build.stage_complete(self.path)


class StageTask(PipelineParameters):
    """One pipeline stage: one atomic output folder ``OUT/stages/<stage>-<hash>/``."""

    stage: ClassVar[str] = ""
    upstream: ClassVar[tuple[type["StageTask"], ...]] = ()

    def requires(self) -> dict[str, "StageTask"]:
        return {cls.stage: self.clone(cls) for cls in self.upstream}

    def own_config(self) -> dict[str, Any]:
        """The values this stage's result depends on (besides its upstream stages)."""
        return self.stage_param_values(self.stage)

    @property
    def stage_hash(self) -> str:
        """Not cached: Luigi reuses task instances across runs in one process, and an edited
        scene must change the hash (the input fingerprint itself is cached on names, sizes and
        modification times)."""
        upstream = {name: task.stage_hash for name, task in self.requires().items()}
        return build.config_hash(self.stage, self.own_config(), upstream)

    @property
    def stage_path(self) -> Path:
        return build.stage_dir(self.out_dir, self.stage, self.stage_hash)

    def output(self) -> StageTarget:
        return StageTarget(self.stage_path)

    def input_path(self, stage: str) -> Path:
        return self.input()[stage].path

    def progress(self, done: int, total: int, message: str) -> None:
        """Forward library progress to the central scheduler's UI."""
        self.set_status_message(f"{self.stage}: {message}")
        self.set_progress_percentage(int(100 * done / max(total, 1)))

    def build(self, tmp: Path) -> dict[str, Any]:
        """Write this stage's results into ``tmp`` (renamed to the stage folder on success)."""
        raise NotImplementedError

    def run(self) -> None:
        self.set_status_message(f"{self.stage}: running ({self.stage_hash})")
        build.remove_stale_stage_temporaries(self.out_dir)  # left by killed runs (dead pids only)
        started = time.perf_counter()
        build.append_build_log(self.out_dir, self.stage, self.stage_hash, "start")
        record = {
            "stage": self.stage,
            "hash": self.stage_hash,
            "params": self.own_config(),
            "upstream": {n: t.stage_hash for n, t in self.requires().items()},
        }
        with build.building_stage_dir(self.stage_path, record) as tmp:
            info = self.build(tmp) or {}
            record["result"] = info
        build.append_build_log(
            self.out_dir, self.stage, self.stage_hash, "done", seconds=round(time.perf_counter() - started, 3)
        )
        self.set_progress_percentage(100)
        self.set_status_message(f"{self.stage}: done")

    def on_failure(self, exception: BaseException) -> str:
        """One clear line for errors users can act on; a traceback otherwise."""
        if isinstance(exception, TagmapError):
            return f"{type(exception).__name__}: {exception}"
        return super().on_failure(exception)


class _OneLineTagmapErrors(logging.Filter):
    """Drop the traceback of TagmapError failures from Luigi's log: the message says it all."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, TagmapError):
            record.msg = f"{record.getMessage()}: {exc}"
            record.args = ()
            record.exc_info = None
            record.exc_text = None
        elif "due to error in" in str(record.msg):
            # a scheduling-time error (e.g. BuildTagMaps' scenes file): Luigi logs the formatted
            # traceback inside the message; keep only the TagmapError's message
            lines = [ln for ln in record.getMessage().splitlines() if ln.strip()]
            if len(lines) > 1 and lines[-1].startswith("tagmap.errors."):
                record.msg = f"{lines[0]} {lines[-1].split(': ', 1)[-1]}"
                record.args = ()
        return True


def install_error_reporting() -> None:
    """Print ``tagmap: error: <message>`` once per failed task and keep Luigi's log short."""
    if getattr(install_error_reporting, "_done", False):
        return
    install_error_reporting._done = True  # type: ignore[attr-defined]
    logger.addFilter(_OneLineTagmapErrors())

    @luigi.Task.event_handler(luigi.Event.BROKEN_TASK)
    def _report_broken(task: luigi.Task, exception: BaseException) -> None:
        if isinstance(exception, TagmapError):
            print(f"tagmap: error: {exception}", file=sys.stderr, flush=True)

    @luigi.Task.event_handler(luigi.Event.FAILURE)
    def _report(task: luigi.Task, exception: BaseException) -> None:
        if isinstance(exception, TagmapError):
            print(f"tagmap: error: {exception}", file=sys.stderr, flush=True)
        out_dir = getattr(task, "out_dir", None)
        scene_dir = getattr(task, "scene_dir", None)
        if out_dir and scene_dir and _owns(out_dir, scene_dir):
            try:
                build.write_build_status(
                    out_dir, "failed", None, f"{type(exception).__name__}: {exception}", str(Path(scene_dir).resolve())
                )
            except OSError:
                pass


def _owns(out_dir: str, scene_dir: str) -> bool:
    """True when OUT is this scene's: its record names this scene, or it has no record and holds
    nothing but this pipeline's bookkeeping. Never write a status into someone else's folder."""
    out = Path(out_dir)
    record = out / build.SCENE_RECORD
    if not record.exists():
        ours = {build.BUILD_STATUS, build.BUILD_LOG, build.STAGES_DIR}
        return not out.exists() or all(p.name in ours or p.name.startswith(".") for p in out.iterdir())
    try:
        return build.read_json(record).get("scene_dir") == str(Path(scene_dir).resolve())
    except ValueError:
        return False
