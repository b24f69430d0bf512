"""Build a map directory from a label-carrying scene folder without Luigi (for evaluation,
ablations and benchmarks): viewpoints from the folder's poses and intrinsics, far plane = the
80th percentile of each frame's depth (paper), optional depth filter, tags from the labels tagger
(optionally through the crop ensemble), then ``save_map`` + ``localize_all``.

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

from tagmap import artifacts
from tagmap.depth import depth_statistics
from tagmap.filters import DEFAULT_MIN_DEPTH_M, CropEnsemble, crop_input, depth_filter
from tagmap.localization import LocalizationOptions, localize_all
from tagmap.scenes.scene_folder import load_depth_m, load_image, load_labels, read_scene_folder
from tagmap.tag_map import TagMap
from tagmap.taggers.base import Tagger, TaggerInput, TagList
from tagmap.taggers.labels import LabelsTagger
from tagmap.viewpoints import DEFAULT_NEAR_M, Viewpoint, ViewpointTable


@dataclass(frozen=True)
class MapOptions:
    """How a map is built from a scene folder (the ablation axes)."""

    crop_ensemble: bool = False
    depth_filter: bool = True
    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    false_positive_rate: float = 0.0
    false_negative_rate: float = 0.0
    min_pixel_fraction: float = 0.005
    seed: int = 0
    independent_crop_noise: bool = True

    def to_dict(self) -> dict:
        return dict(vars(self))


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
        frames.append(FrameData(f.frame_id, vp, load_image(f), load_labels(f), str(f.image_path)))
    return frames


def tag_frames(frames: list[FrameData], scene_dir: str | Path, options: MapOptions) -> TagMap:
    """Viewpoints (depth filter applied as ``kept``) and the labels tagger's tags of kept frames."""
    vps = []
    for fd in frames:
        vp = Viewpoint(**{**vars(fd.viewpoint)})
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
    tags, vids, conf = [], [], []
    batch = 16
    for s in range(0, len(kept), batch):
        part = kept[s : s + batch]
        out = tagger.tag_batch([TaggerInput(fd.image, fd.labels, fd.path) for fd in part])
        for fd, tag_list in zip(part, out):
            for t, c in tag_list:
                tags.append(t)
                vids.append(fd.frame_id)
                conf.append(c)
    return TagMap(vt, tags, vids, conf)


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
