"""One options class per pipeline stage, and ``BuildOptions`` bundling them.

Field names are the Luigi parameter names of ``luigi --module pipeline BuildTagMap`` (a public
contract: ``--sfm-matching``, ``--mesh-voxel-m``, ``--tagger-device`` ...); the command-line flags
of ``tagmap`` commands use the same names. ``far_cap_m`` is one parameter that feeds two stages:
the depth stage (far planes) and localization (frustum ends). Defaults are the paper's.

Standard library only (see ``tagmap.options``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from tagmap.errors import InputError, TagmapError
from tagmap.localization.options import LocalizationOptions, far_cap_option
from tagmap.options import Options, option
from tagmap.readers import POSE_CONVENTIONS
from tagmap.sfm.options import PosesOptions  # the poses stage's options live with sfm
from tagmap.sfm.options import SfmOptions as SfmOptions  # the name before issue 19, still importable here
from tagmap.taggers import LABELS_MIN_PIXEL_FRACTION

DEPTH_HOLES = ("ignore", "count")
KEYFRAME_MODES = ("auto", "true", "false")


def input_formats() -> tuple[str, ...]:
    """``auto`` and the names of the registered readers (entry-point group ``tagmap.readers``)."""
    from tagmap.readers import reader_names

    return ("auto", *reader_names())


@dataclass(frozen=True)
class IngestOptions(Options):
    """Stage 1: how the scene folder is read into the canonical frame table."""

    STAGE = "ingest"

    input_format: str = option("auto", "input format, detected by default", choices=input_formats)
    depth_scale: float | None = option(
        None,
        "stored depth units per metre (1000 = millimetre PNG, 1 = float metres); default: the format's",
        exclusive_minimum=0.0,
        example=1000.0,
    )
    depth_max_m: float | None = option(
        None, "depth readings beyond this many metres are invalid (default: no cap)", exclusive_minimum=0.0, example=8.0
    )
    pose_convention: str | None = option(
        None,
        "how 7-Scenes-style pose files store poses (docs/conventions.md); default: the format's",
        choices=POSE_CONVENTIONS,
        example="camera_to_world",
    )
    intrinsics_file: str | None = option(
        None,
        "pinhole intrinsics of an image folder (3x3 K text or JSON); default: from SfM",
        example="/data/scene/camera-intrinsics.txt",
    )
    skip_bad_frames: bool = option(
        False, "drop unreadable frames / all-zero depth with the reason in the manifest instead of stopping"
    )
    max_frames: int | None = option(
        None, "use at most this many frames after the stride (default: all)", minimum=1, example=20
    )
    stride: int = option(1, "use every Nth frame", minimum=1)
    images_dir: str | None = option(
        None,
        "image folder of a COLMAP model, relative to the scene folder and inside it (hloc: the model in "
        "outputs/sfm, the images elsewhere); default: images/ beside the model",
        example="datasets/images",
    )
    up: str | None = option(
        None,
        "the world's up direction as x,y,z or +z/-y (recorded in the manifest); default: the input's, if it has one",
        example="0,0,1",
    )


@dataclass(frozen=True)
class KeyframesOptions(Options):
    """Stage 2b (keyframes): the frames that add views (``tagmap.keyframes``); the others are left
    out of every later stage (mesh, depth statistics, tagging, the map, the pose graph)."""

    STAGE = "keyframes"

    keyframes: str = option(
        "auto",
        "keep only keyframes (frames that add views, by pose change and view overlap); auto: on for sequences "
        "(RGB-D and tracked captures, images whose names sort as a video), off for unordered photo sets",
        choices=KEYFRAME_MODES,
    )
    keyframe_max_translation_m: float = option(
        0.3, "a keyframe covers a frame only when its camera centre is within this many metres", exclusive_minimum=0.0
    )
    keyframe_max_rotation_deg: float = option(
        20.0, "... and its viewing direction within this many degrees", exclusive_minimum=0.0, maximum=180.0
    )
    keyframe_min_overlap: float = option(
        0.8,
        "... and it sees at least this share of the frame's view (depth samples or SfM points; 1: keep every frame "
        "that shows anything new)",
        minimum=0.0,
        maximum=1.0,
    )

    def hash_dict(self) -> dict[str, Any]:
        values = super().hash_dict()
        if self.keyframes == "false":  # the thresholds change nothing: switching them does not rebuild
            values = {"keyframes": "false"}
        return values


@dataclass(frozen=True)
class MeshOptions(Options):
    """Stage 3: the scene mesh (TSDF fusion of depth, else Poisson on the SfM points)."""

    STAGE = "mesh"

    mesh_voxel_m: float = option(0.03, "TSDF voxel edge in metres (depth inputs)", exclusive_minimum=0.0)
    mesh_depth_max_m: float | None = option(
        None,
        "TSDF ignores depth beyond this many metres (default: depth_max_m, else 5)",
        exclusive_minimum=0.0,
        example=4.0,
    )
    mesh_poisson_depth: int = option(8, "Poisson octree depth (inputs without depth: mesh from SfM points)", minimum=1)


@dataclass(frozen=True)
class DepthOptions(Options):
    """Stage 4: per-viewpoint depth statistics, far planes and the depth filter."""

    STAGE = "depth"

    depth_filter: bool = option(True, "drop viewpoints whose mean or median depth is under min_depth_m (paper)")
    min_depth_m: float = option(0.6, "the depth filter's threshold in metres (paper: 0.6)", minimum=0.0)
    far_cap_m: float = far_cap_option()
    depth_holes: str = option(
        "ignore",
        "zero-depth pixels (holes) in the mean / median / p80: ignore them, or count them as 0 m (the authors' "
        "code: shorter far planes, more views dropped)",
        choices=DEPTH_HOLES,
    )
    depth_grid: str = option(
        "16x7",
        "surface grid stored per viewpoint (viewpoints.parquet depth_grid, for --voting surface): COLSxROWS "
        "cells of min and max depth (16x7: 230 bytes), COLSxROWS:P,P planes by percentile, at most 256 "
        "bytes; none: no grid",
        metavar="GRID",
    )

    def _problems(self) -> list[tuple[str, str]]:
        from tagmap.surface import parse_grid_spec  # the grid's layout lives with its encoder

        try:
            parse_grid_spec(self.depth_grid)
        except ValueError as exc:
            return [("depth_grid", f"{self.depth_grid!r}: {exc}")]
        return []


TAGGER_NUMERICS = "float32"  # every tagger on every device (no autocast / half precision)


@dataclass(frozen=True)
class TaggingOptions(Options):
    """Stage 5: the tagger, its files and the crop ensemble.

    ``hash_dict`` adds what the names alone do not pin: the tagger implementation's version and,
    for a registered RAM model, its checkpoint's sha256 (``tagmap models``).
    """

    STAGE = "tagging"
    # option -> constructor keyword of the model taggers (ram, ram_plus, efficientnet-lite0)
    CONSTRUCTOR_KEYWORDS: ClassVar[dict[str, str]] = {
        "tagger_model": "model",
        "tagger_checkpoint": "checkpoint",
        "tagger_config": "model_config",
        "tag_list": "tag_list",
        "thresholds": "thresholds",
        "tagger_device": "device",
        "tagger_threads": "num_threads",
        "batch_size": "batch_size",
    }

    tagger: str = option(
        "auto",
        "tagger name (entry-point group tagmap.taggers); auto: labels for scene folders with labels, "
        "else efficientnet-lite0",
    )
    tagger_model: str | None = option(
        None,
        "ram/ram_plus: a model registered with `tagmap models` (default ram_plus_swin_large_14m / "
        "ram_swin_large_14m); --tagger-checkpoint wins",
        config=("tagger", "model"),
        example="ram_plus_swin_large_14m",
    )
    tagger_checkpoint: str | None = option(
        None,
        "RAM/RAM++ weights-only checkpoint (.pth)",
        config=("tagger", "checkpoint"),
        example="/models/ram_swin_large_14m.pth",
    )
    tagger_config: str | None = option(
        None, "RAM/RAM++ model config (JSON)", config=("tagger", "config"), example="/models/ram_swin_large_14m.json"
    )
    tag_list: str | None = option(
        None, "RAM tag list file, one tag per line", config=("tagger", "tag-list"), example="data/ram/ram_tag_list.txt"
    )
    thresholds: str | None = option(
        None,
        "RAM per-tag thresholds file, one per line",
        config=("tagger", "thresholds"),
        example="data/ram/ram_tag_list_threshold.txt",
    )
    tagger_device: str = option(
        "cpu",
        "torch device of the tagger (cpu, cuda, cuda:0); run-only: every device computes in float32 (no autocast), "
        "so it is out of the stage hash (the numerics are in)",
        config=("tagger", "device"),
        significant=False,
    )
    tagger_threads: int | None = option(
        None,
        "torch CPU threads of the tagger (default: torch's, one per core; 1 when the machine is busy: a 1-minute "
        "load average of at least the cores + 0.5, where threads would wait for each other)",
        significant=False,
        config=("tagger", "threads"),
        minimum=1,
        example=1,
    )
    batch_size: int = option(
        8, "images per tagging batch (= per resumable chunk file)", config=("tagger", "batch-size"), minimum=1
    )
    crop_ensemble: bool = option(True, "keep a tag only when the full image and both crops agree (paper)")
    crop_fractions: tuple[float, ...] = option(
        (0.05, 0.10),
        "crop ensemble margins (fractions of the image side), comma-separated",
        exclusive_minimum=0.0,
        exclusive_maximum=0.5,
    )
    labels_min_pixel_fraction: float | None = option(
        None,
        f"labels tagger: an instance must cover this share of the image (default {LABELS_MIN_PIXEL_FRACTION:g})",
        minimum=0.0,
        example=LABELS_MIN_PIXEL_FRACTION,
    )
    labels_false_positive_rate: float | None = option(
        None, "labels tagger: simulated false positive rate (default 0)", minimum=0.0, maximum=1.0, example=0.0
    )
    labels_false_negative_rate: float | None = option(
        None, "labels tagger: simulated false negative rate (default 0)", minimum=0.0, maximum=1.0, example=0.0
    )
    labels_seed: int | None = option(None, "labels tagger: noise seed (default 0)", example=0)

    def hash_dict(self) -> dict[str, Any]:
        # the device is run-only (docs/pipeline.md: out of the hashes unless it changes numerics); what it
        # computes in is hashed, so an autocast option would rebuild the stage
        return {**super().hash_dict(), **tagger_identity(self), "numerics": TAGGER_NUMERICS}

    def tagger_kwargs(self, name: str, instances_path: str | None = None) -> dict[str, Any]:
        """Constructor options of tagger ``name`` (the resolved one, not ``auto``); unset = default.
        Which options a tagger takes is the tagger's (``Tagger.option_keywords``)."""
        from tagmap.taggers import tagger_class

        opts = tagger_class(name).option_keywords(self)
        if name == "labels" and instances_path:
            opts["instances"] = instances_path
        return opts


AUTO_TAGGERS = ("labels", "efficientnet-lite0")  # what "auto" can resolve to


@functools.lru_cache(maxsize=16)
def _implementation_versions(names: tuple[str, ...]) -> dict[str, str]:
    from tagmap.taggers import tagger_class

    versions: dict[str, str] = {}
    for name in names:
        try:
            versions[name] = str(tagger_class(name).version)
        except TagmapError as exc:  # an unknown tagger fails the stage with this message
            versions[name] = f"unavailable: {exc}"
    return versions


def tagger_identity(options: TaggingOptions) -> dict[str, Any]:
    """What the tagger's name and paths do not pin, for the stage hash: the implementation
    version of the tagger (of both candidates for ``auto``) and, when a RAM tagger uses a model
    registered with ``tagmap models`` (no explicit checkpoint), that checkpoint's sha256."""
    names = AUTO_TAGGERS if options.tagger == "auto" else (options.tagger,)
    versions = dict(_implementation_versions(names))
    sha256 = None
    if options.tagger in ("ram", "ram_plus") and not options.tagger_checkpoint:
        from tagmap.models import DEFAULT_MODELS, read_record

        name = options.tagger_model or DEFAULT_MODELS.get(options.tagger)
        try:
            record = read_record(name) if name else None
        except TagmapError:  # an unreadable record fails the stage with its message
            record = None
        sha256 = ((record or {}).get("checkpoint") or {}).get("sha256")
    return {"tagger_implementation": versions, "checkpoint_sha256": sha256}


@dataclass(frozen=True)
class ExportOptions(Options):
    """Stage 6: joins the depth stage's viewpoints and the tag rows, and adds the room tags
    inferred from the objects each viewpoint shows (``tagmap.rooms``, issue 13).

    ``hash_dict`` adds the sha256 of the room rule table, so an edited table rebuilds the stage.
    """

    STAGE = "export"

    room_inference: bool = option(
        True,
        "add room tags (kitchen, bedroom, ...) inferred per viewpoint from the objects it shows, as tags.parquet "
        "rows of source 'inferred' (rules: data/room_tags.tsv or --room-rules)",
    )
    room_min_confidence: float = option(
        0.0, "room inference uses only rules of at least this confidence", minimum=0.0, maximum=1.0, metavar="C"
    )
    room_rules: str | None = option(
        None,
        "room rule table (TSV: object_tag, room_tag, confidence); default: the shipped data/room_tags.tsv",
        example="my_room_rules.tsv",
    )

    def hash_dict(self) -> dict[str, Any]:
        values = super().hash_dict()
        if self.room_inference:
            from tagmap.rooms import rules_sha256

            values["room_rules_sha256"] = rules_sha256(self.room_rules)
        return values


@dataclass(frozen=True)
class PoseGraphOptions(Options):
    """Stage 7: the pose graph over the kept viewpoints."""

    STAGE = "pose_graph"

    graph_radius_m: float = option(
        2.0, "join two kept viewpoints closer than this whose segment misses the mesh", exclusive_minimum=0.0
    )


KeyframeOptions = KeyframesOptions  # the name before issue 19

STAGE_OPTIONS: dict[str, type[Options]] = {
    "ingest": IngestOptions,
    "poses": PosesOptions,
    "keyframes": KeyframesOptions,
    "mesh": MeshOptions,
    "depth": DepthOptions,
    "tagging": TaggingOptions,
    "export": ExportOptions,
    "pose_graph": PoseGraphOptions,
    "proposals": LocalizationOptions,
}


def option_names(stages: tuple[str, ...] | None = None) -> list[str]:
    """Every option (Luigi parameter) name of ``stages`` (default all), each once, in stage order."""
    names: list[str] = []
    for stage, cls in STAGE_OPTIONS.items():
        if stages is None or stage in stages:
            names.extend(f.name for f in cls.option_fields() if f.name not in names)
    return names


@dataclass(frozen=True)
class BuildOptions:
    """The options of every stage of one build (``tagmap.driver.build_map``, ``BuildTagMap``).

    ``from_flat`` takes the Luigi parameter names (``min_depth_m=0.8``); ``far_cap_m`` goes to
    both the depth stage and localization, which must agree.
    """

    ingest: IngestOptions = field(default_factory=IngestOptions)
    poses: PosesOptions = field(default_factory=PosesOptions)
    keyframes: KeyframesOptions = field(default_factory=KeyframesOptions)
    mesh: MeshOptions = field(default_factory=MeshOptions)
    depth: DepthOptions = field(default_factory=DepthOptions)
    tagging: TaggingOptions = field(default_factory=TaggingOptions)
    export: ExportOptions = field(default_factory=ExportOptions)
    pose_graph: PoseGraphOptions = field(default_factory=PoseGraphOptions)
    proposals: LocalizationOptions = field(default_factory=LocalizationOptions)

    def __post_init__(self) -> None:
        if self.depth.far_cap_m != self.proposals.far_cap_m:
            raise InputError(
                f"far_cap_m differs between the depth stage ({self.depth.far_cap_m:g}) and localization "
                f"({self.proposals.far_cap_m:g}); it is one setting: pass --far-cap-m once"
            )

    @classmethod
    def from_flat(cls, values: Mapping[str, Any] | None = None, **more: Any) -> BuildOptions:
        """From Luigi-named values (unknown names refused, one line naming the name)."""
        flat = {**(values or {}), **more}
        known = set(option_names())
        for name in flat:
            if name not in known:
                raise InputError(f"unknown build option {name!r}; see docs/pipeline.md for every option")
        parts = {
            stage: opts_cls.from_dict({f.name: flat[f.name] for f in opts_cls.option_fields() if f.name in flat})
            for stage, opts_cls in STAGE_OPTIONS.items()
        }
        return cls(**parts)  # type: ignore[arg-type]

    def stages(self) -> dict[str, Options]:
        return {stage: getattr(self, stage) for stage in STAGE_OPTIONS}

    def flat(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for opts in self.stages().values():
            out.update(opts.to_dict())
        return out

    def replace(self, **flat: Any) -> BuildOptions:
        """A copy with some Luigi-named values changed (``far_cap_m`` in both stages)."""
        return BuildOptions.from_flat({**self.flat(), **flat})

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Per stage, its options (what the manifest's ``parameters`` holds)."""
        return {stage: opts.to_dict() for stage, opts in self.stages().items()}


def _check_shared_definitions() -> None:
    """A name two stages share (far_cap_m) must be the same definition in both."""
    seen: dict[str, Any] = {}
    for cls in STAGE_OPTIONS.values():
        for f in cls.option_fields():
            f = dataclasses.replace(f, group=None)  # the same option, wherever a class nests it
            if f.name in seen and dataclasses.astuple(seen[f.name]) != dataclasses.astuple(f):
                raise TypeError(f"option {f.name} is declared differently by two stages")
            seen[f.name] = f


_check_shared_definitions()
