"""Build a map directory from a label-carrying scene folder without Luigi (for evaluation,
ablations and benchmarks): viewpoints from the folder's poses and intrinsics, far plane = the
80th percentile of each frame's depth (paper), optional depth filter, the surface grid of each
depth image, tags from the labels tagger (optionally through the crop ensemble), room tags
inferred from the objects, then ``save_map`` + ``localize_all``.

The pipeline (``luigi --module pipeline BuildTagMap``) does the same with SfM, meshing and
caching; this shortcut exists so an evaluation of many variants costs seconds per scene.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from tagmap.depth import depth_statistics
from tagmap.filters import DEFAULT_MIN_DEPTH_M, CropEnsemble, crop_input, depth_filter
from tagmap.localization import LocalizationOptions, localize_all
from tagmap.mapdir import artifacts
from tagmap.scenes.scene_folder import load_depth_m, load_image, load_labels, read_scene_folder
from tagmap.surface import GridLayout, encode_depth_grid
from tagmap.tag_map import TagMap
from tagmap.taggers.base import Tagger, TaggerInput, TagList
from tagmap.taggers.labels import LabelsTagger
from tagmap.viewpoints import DEFAULT_NEAR_M, Viewpoint, ViewpointTable


@dataclass(frozen=True)
class MapOptions:
    """How a map is built from a scene folder (the ablation and fidelity axes).

    The issue-13 fields follow the pipeline's defaults (``DepthOptions``, ``ExportOptions``):
    depth_holes:         zero-depth pixels in mean / median / p80: "ignore", or "count" (the authors).
    depth_grid:          surface grid per viewpoint ("16x7", "16x12:0", ... or "none"; ``tagmap.surface``).
    room_inference:      add room tags inferred from the objects (``tagmap.rooms``);
                         ``room_min_confidence`` its rules' floor.
    hide_rooms:          drop the labels tagger's own room tags (it tags a room from its floor and
                         walls, which real taggers rarely do): regions then come from inference only.
    dropout_classes:     pixels of these classes get depth 0 (a sensor-hole model: glass, screens).
    """

    crop_ensemble: bool = False
    depth_filter: bool = True
    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    false_positive_rate: float = 0.0
    false_negative_rate: float = 0.0
    min_pixel_fraction: float = 0.005
    seed: int = 0
    independent_crop_noise: bool = True
    depth_holes: str = "ignore"
    depth_grid: str = "16x7"
    room_inference: bool = True
    room_min_confidence: float = 0.0
    hide_rooms: bool = False
    dropout_classes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        from tagmap.stages.options import DepthOptions

        DepthOptions(depth_holes=self.depth_holes, depth_grid=self.depth_grid)  # the same checks
        object.__setattr__(self, "dropout_classes", tuple(self.dropout_classes))

    def to_dict(self) -> dict:
        d = dict(vars(self))
        d["dropout_classes"] = list(self.dropout_classes)
        return d


class CropsWithOwnNoise(CropEnsemble):
    """The crop ensemble, with each crop tagged under its own key (``path#crop0.05``).

    The labels tagger seeds its noise by image path, so plain crops of one frame would repeat
    the frame's false positives exactly and the ensemble could never filter them. A real
    tagger's hallucinations differ between crops (that is why the paper's ensemble raises
    precision); a distinct key per crop models that.
    """

    def tag_batch(self, inputs: Sequence[TaggerInput]) -> list[TagList]:
        views = 1 + len(self.crop_fractions)
        expanded: list[TaggerInput] = []
        for item in inputs:
            expanded.append(item)
            for f in self.crop_fractions:
                crop = crop_input(item, f)
                expanded.append(TaggerInput(crop.image, crop.labels, f"{item.path}#crop{f:g}"))
        tagged = self.tagger.tag_batch(expanded)
        out: list[TagList] = []
        for k in range(len(inputs)):
            full, *crops = tagged[k * views : (k + 1) * views]
            agreed = set.intersection(*({t for t, _ in c} for c in crops))
            out.append([(t, c) for t, c in full if t in agreed])
        return out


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


def _viewpoint(fd: FrameData, options: MapOptions, class_ids: dict[str, set[int]]) -> Viewpoint:
    """The frame's viewpoint under the options' depth rules (holes, dropout, surface grid)."""
    vp = Viewpoint(**{**vars(fd.viewpoint)})
    depth = fd.depth
    if depth is None:
        return vp
    dropped = set().union(*(class_ids.get(c, set()) for c in options.dropout_classes))
    if dropped and fd.labels is not None:
        depth = depth.copy()
        depth[np.isin(fd.labels, sorted(dropped))] = 0.0
    if options.depth_holes != "ignore" or depth is not fd.depth:
        st = depth_statistics(depth, holes=options.depth_holes)
        vp.depth_mean_m, vp.depth_median_m, vp.depth_p80_m, vp.far_m = st["mean"], st["median"], st["p80"], st["p80"]
    layout = GridLayout.from_spec(options.depth_grid)
    if layout is not None and np.isfinite(depth).any() and (depth > 0).any():
        vp.depth_grid = encode_depth_grid(depth, layout)
    return vp


def tag_frames(frames: list[FrameData], scene_dir: str | Path, options: MapOptions) -> TagMap:
    """Viewpoints (depth filter applied as ``kept``) and the labels tagger's tags of kept frames,
    plus the room tags inferred from them when ``options.room_inference``."""
    class_ids = _class_ids(scene_dir) if options.dropout_classes else {}
    vps = []
    for fd in frames:
        vp = _viewpoint(fd, options, class_ids)
        if options.depth_filter:
            reason = depth_filter(vp.depth_mean_m, vp.depth_median_m, options.min_depth_m)
            vp.kept, vp.filter_reason = reason is None, reason
        vps.append(vp)
    vt = ViewpointTable.from_viewpoints(vps)
    tagger: Tagger = LabelsTagger(
        instances=Path(scene_dir) / "instances.json",
        min_pixel_fraction=options.min_pixel_fraction,
        false_positive_rate=options.false_positive_rate,
        false_negative_rate=options.false_negative_rate,
        seed=options.seed,
    )
    if options.crop_ensemble:
        tagger = CropsWithOwnNoise(tagger) if options.independent_crop_noise else CropEnsemble(tagger)
    kept = [fd for fd, vp in zip(frames, vps) if vp.kept]
    room_classes: set[str] = set()
    if options.hide_rooms:
        from tagmap.scenes.scene_folder import read_instances_json

        rooms = read_instances_json(Path(scene_dir) / "instances.json")[1]
        room_classes = {r.class_name for r in rooms} | {r.name for r in rooms}
    tags, vids, conf = [], [], []
    batch = 16
    for s in range(0, len(kept), batch):
        part = kept[s : s + batch]
        out = tagger.tag_batch([TaggerInput(fd.image, fd.labels, fd.path) for fd in part])
        for fd, tag_list in zip(part, out):
            for t, c in tag_list:
                if t in room_classes:
                    continue
                tags.append(t)
                vids.append(fd.frame_id)
                conf.append(c)
    tm = TagMap(vt, tags, vids, conf)
    if options.room_inference:
        from tagmap.rooms import infer_room_tags

        tm = infer_room_tags(tm, min_confidence=options.room_min_confidence)
    return tm


def build_map(
    scene_dir: str | Path,
    map_dir: str | Path | None = None,
    options: MapOptions = MapOptions(),
    params: LocalizationOptions | None = None,
    frames: list[FrameData] | None = None,
    progress: bool = False,
) -> tuple[TagMap, pa.Table]:
    """Tag map + proposals of a scene folder; written to ``map_dir`` when given."""
    params = params or LocalizationOptions()
    frames = frames if frames is not None else load_frames(scene_dir, progress=progress)
    tm = tag_frames(frames, scene_dir, options)
    proposals = localize_all(tm, params, progress=progress)
    if map_dir is not None:
        manifest = artifacts.build_manifest(
            source={"scene_dir": str(scene_dir), "builder": "tagmap.evaluation.mapping.build_map"},
            tagger={"name": "labels", "options": options.to_dict()},
            localization=params.to_dict(),
        )
        artifacts.save_map(map_dir, tm, manifest)
        artifacts.write_proposals(Path(map_dir) / artifacts.PROPOSALS_FILE, proposals)
    return tm, proposals
