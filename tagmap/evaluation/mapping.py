"""The evaluation's map builder: a label-carrying scene folder -> tag map + proposals, built
with the pipeline's options (``BuildOptions``: the stages' option classes, their names and
defaults; issue 19, "one map builder") and the pipeline's parts: the keyframe selector
(``tagmap.keyframes``), per-viewpoint depth statistics with the far cap, the depth filter and the
surface grid (``DepthOptions``), the labels tagger built from ``TaggingOptions`` inside the
pipeline's crop ensemble (each crop draws its own label noise), the room inference of the export
stage (``ExportOptions``) and ``localize_all`` (``LocalizationOptions``).

It runs in one process on the scene folder's own poses and sensor depth (no SfM, mesh or pose
graph: those stages add nothing a scene folder with depth needs), so an evaluation of many
variants costs seconds per scene. What the evaluation simulates about the *input* is apart, in
``SceneInputs``: room tags hidden from the labels tagger (a real tagger rarely tags a room from
its floor and walls) and classes whose depth the sensor misses.

The pipeline (``luigi --module pipeline BuildTagMap``, ``tagmap.driver.build_map``) builds the
same map from the same options; docs/evaluation.md lists what differs and the figures the move
to the pipeline's options changed.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tagmap.depth import depth_statistics
from tagmap.filters import CropEnsemble, depth_filter_arrays
from tagmap.keyframes import FrameView, KeyframeRule, depth_samples, select_keyframes
from tagmap.localization import LocalizationOptions, localize_all
from tagmap.mapdir import artifacts
from tagmap.scenes.scene_folder import load_depth_m, load_image, load_labels, read_scene_folder
from tagmap.stages.options import BuildOptions, DepthOptions, KeyframesOptions
from tagmap.surface import GridLayout, encode_depth_grid
from tagmap.tag_map import TagMap
from tagmap.taggers import create_tagger
from tagmap.taggers.base import Tagger, TaggerInput
from tagmap.viewpoints import DEFAULT_NEAR_M, Viewpoint, ViewpointTable

# the evaluation's maps use the labels tagger (ground-truth classes, with optional noise)
EVALUATION_DEFAULTS: dict[str, Any] = {"tagger": "labels"}
# names of the former evaluation-only MapOptions -> the pipeline's option (Luigi parameter) names
OLD_NAMES = {
    "false_positive_rate": "labels_false_positive_rate",
    "false_negative_rate": "labels_false_negative_rate",
    "min_pixel_fraction": "labels_min_pixel_fraction",
    "seed": "labels_seed",
}


@dataclass(frozen=True)
class SceneInputs:
    """What the evaluation changes about the input (not how the map is built).

    hide_rooms:       drop the labels tagger's own room tags (it tags a room from its floor and
                      walls, which real taggers rarely do): regions then come from inference only.
    dropout_classes:  pixels of these classes get depth 0 (a sensor-hole model: glass, screens).
    """

    hide_rooms: bool = False
    dropout_classes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "dropout_classes", tuple(self.dropout_classes))


def map_options(values: Mapping[str, Any] | None = None, **more: Any) -> tuple[BuildOptions, SceneInputs]:
    """The pipeline's options of an evaluation map, and its scene inputs, from flat values: the
    pipeline's names (``crop_ensemble``, ``labels_false_positive_rate``, ``keyframes`` ...), the
    former ``MapOptions`` names as aliases (``false_positive_rate`` ..., ``keyframes`` True/False)
    and ``hide_rooms`` / ``dropout_classes``. Unset: the pipeline's defaults, with the labels
    tagger. Unknown names: one InputError line."""
    flat = {**EVALUATION_DEFAULTS, **(values or {}), **more}
    scene = SceneInputs(
        hide_rooms=bool(flat.pop("hide_rooms", False)), dropout_classes=tuple(flat.pop("dropout_classes", ()))
    )
    for old, new in OLD_NAMES.items():
        if old in flat:
            flat[new] = flat.pop(old)
    if isinstance(flat.get("keyframes"), bool):
        flat["keyframes"] = "true" if flat["keyframes"] else "false"
    return BuildOptions.from_flat(flat), scene


def options_record(options: BuildOptions, scene: SceneInputs) -> dict[str, Any]:
    """The options an evaluation map was built with (its manifest's ``tagger.options``)."""
    record: dict[str, Any] = {}
    for stage in ("keyframes", "depth", "tagging", "export"):
        record.update(getattr(options, stage).to_dict())
    return {**record, "hide_rooms": scene.hide_rooms, "dropout_classes": list(scene.dropout_classes)}


@dataclass
class FrameData:
    """What tagging needs of one frame, loaded once and reused by every variant."""

    frame_id: str
    viewpoint: Viewpoint
    image: np.ndarray
    labels: np.ndarray | None
    path: str
    depth: np.ndarray | None = None


def load_frames(scene_dir: str | Path, progress: bool = False) -> list[FrameData]:
    scene = read_scene_folder(scene_dir, require_instances=True)
    frames = []
    iterator = scene.frames
    if progress:
        from tqdm import tqdm

        iterator = tqdm(scene.frames, desc="read frames", unit="frame", file=sys.stderr)
    for f in iterator:
        depth = load_depth_m(f, scene.depth_scale)
        stats = depth_statistics(depth) if depth is not None else {"mean": np.nan, "median": np.nan, "p80": np.nan}
        vp = Viewpoint(
            f.frame_id,
            str(f.image_path),
            f.T_world_cam,
            f.intrinsics,
            near_m=DEFAULT_NEAR_M,
            far_m=stats["p80"],
            depth_mean_m=stats["mean"],
            depth_median_m=stats["median"],
            depth_p80_m=stats["p80"],
        )
        frames.append(FrameData(f.frame_id, vp, load_image(f), load_labels(f), str(f.image_path), depth))
    return frames


def _class_ids(scene_dir: str | Path) -> dict[str, set[int]]:
    from tagmap.scenes.scene_folder import read_instances_json

    ids: dict[str, set[int]] = {}
    for inst in read_instances_json(Path(scene_dir) / "instances.json")[0]:
        ids.setdefault(inst.class_name, set()).add(int(inst.id))
    return ids


def _viewpoint(fd: FrameData, depth: DepthOptions, scene: SceneInputs, class_ids: dict[str, set[int]]) -> Viewpoint:
    """The frame's viewpoint under the depth stage's rules (holes, far cap, surface grid) and the
    scene inputs' depth dropout."""
    vp = Viewpoint(**{**vars(fd.viewpoint)})
    image = fd.depth
    if image is None:
        return vp
    dropped = set().union(*(class_ids.get(c, set()) for c in scene.dropout_classes))
    if dropped and fd.labels is not None:
        image = image.copy()
        image[np.isin(fd.labels, sorted(dropped))] = 0.0
    if depth.depth_holes != "ignore" or image is not fd.depth:
        st = depth_statistics(image, holes=depth.depth_holes)
        vp.depth_mean_m, vp.depth_median_m, vp.depth_p80_m = st["mean"], st["median"], st["p80"]
    if np.isfinite(vp.depth_p80_m):
        vp.far_m = min(float(vp.depth_p80_m), float(depth.far_cap_m))  # as tagmap.depth.viewpoint_depth_stats
    layout = GridLayout.from_spec(depth.depth_grid)
    if layout is not None and np.isfinite(image).any() and (image > 0).any():
        vp.depth_grid = encode_depth_grid(image, layout)
    return vp


def keyframes_of(frames: list[FrameData], options: KeyframesOptions) -> list[FrameData]:
    """The frames the pipeline's keyframes stage keeps: a scene folder is a sequence, so ``auto``
    selects keyframes; ``false``: every frame."""
    if options.keyframes == "false":
        return list(frames)
    views = [
        FrameView(
            fd.frame_id,
            fd.viewpoint.T_world_cam,
            fd.viewpoint.intrinsics,
            depth=None if fd.depth is None else depth_samples(fd.depth),
        )
        for fd in frames
    ]
    rule = KeyframeRule(
        options.keyframe_max_translation_m, options.keyframe_max_rotation_deg, options.keyframe_min_overlap
    )
    keep = set(select_keyframes(views, rule).keyframe_ids)
    return [fd for fd in frames if fd.frame_id in keep]


def tag_frames(
    frames: list[FrameData], scene_dir: str | Path, options: BuildOptions, scene: SceneInputs = SceneInputs()
) -> TagMap:
    """Viewpoints of the keyframes (depth filter applied as ``kept``) and the tags of the kept
    frames from the tagger ``options.tagging`` describes (the labels tagger by default, through
    the crop ensemble when on), plus the room tags inferred from them when
    ``options.export.room_inference``."""
    frames = keyframes_of(frames, options.keyframes)
    class_ids = _class_ids(scene_dir) if scene.dropout_classes else {}
    vps = [_viewpoint(fd, options.depth, scene, class_ids) for fd in frames]
    if options.depth.depth_filter and vps:
        kept, reasons = depth_filter_arrays(
            np.array([v.depth_mean_m for v in vps], dtype=np.float64),
            np.array([v.depth_median_m for v in vps], dtype=np.float64),
            min_depth_m=float(options.depth.min_depth_m),
        )
        for vp, k, r in zip(vps, kept, reasons, strict=True):
            vp.kept, vp.filter_reason = bool(k), r
    vt = ViewpointTable.from_viewpoints(vps)
    name = "labels" if options.tagging.tagger == "auto" else options.tagging.tagger
    tagger: Tagger = create_tagger(name, **options.tagging.tagger_kwargs(name, str(Path(scene_dir) / "instances.json")))
    crops = tuple(float(c) for c in options.tagging.crop_fractions)
    if options.tagging.crop_ensemble and crops:
        tagger = CropEnsemble(tagger, crops)
    kept_frames = [fd for fd, vp in zip(frames, vps) if vp.kept]
    room_classes: set[str] = set()
    if scene.hide_rooms:
        from tagmap.scenes.scene_folder import read_instances_json

        rooms = read_instances_json(Path(scene_dir) / "instances.json")[1]
        room_classes = {r.class_name for r in rooms} | {r.name for r in rooms}
    tags, vids, conf = [], [], []
    batch = 16
    for s in range(0, len(kept_frames), batch):
        part = kept_frames[s : s + batch]
        out = tagger.tag_batch([TaggerInput(fd.image, fd.labels, fd.path) for fd in part])
        for fd, tag_list in zip(part, out):
            for t, c in tag_list:
                if t in room_classes:
                    continue
                tags.append(t)
                vids.append(fd.frame_id)
                conf.append(c)
    tm = TagMap(vt, tags, vids, conf)
    if options.export.room_inference:
        from tagmap.rooms import infer_room_tags, read_room_rules

        tm = infer_room_tags(tm, read_room_rules(options.export.room_rules), options.export.room_min_confidence)
    return tm


def build_evaluation_map(
    scene_dir: str | Path,
    map_dir: str | Path | None = None,
    options: BuildOptions | None = None,
    params: LocalizationOptions | None = None,
    frames: list[FrameData] | None = None,
    progress: bool = False,
    scene: SceneInputs = SceneInputs(),
) -> tuple[TagMap, pa.Table]:
    """Tag map + proposals of a scene folder; written to ``map_dir`` when given. ``options``:
    the pipeline's (default: its defaults with the labels tagger, :func:`map_options`);
    ``params``: the localization options (default ``options.proposals``)."""
    options = options if options is not None else map_options()[0]
    params = params or options.proposals
    frames = frames if frames is not None else load_frames(scene_dir, progress=progress)
    tm = tag_frames(frames, scene_dir, options, scene)
    proposals = localize_all(tm, params, progress=progress)
    if map_dir is not None:
        manifest = artifacts.build_manifest(
            source={"scene_dir": str(scene_dir), "builder": "tagmap.evaluation.mapping.build_evaluation_map"},
            tagger={"name": options.tagging.tagger, "options": options_record(options, scene)},
            localization=params.to_dict(),
        )
        artifacts.save_map(map_dir, tm, manifest)
        artifacts.write_proposals(Path(map_dir) / artifacts.PROPOSALS_FILE, proposals)
    return tm, proposals


build_map = build_evaluation_map  # the name before issue 19 (tagmap.driver.build_map is the pipeline's)
