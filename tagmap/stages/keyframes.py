"""Stage 2b, keyframes: the frames that add views (``tagmap.keyframes``), by pose change and view
overlap. Every later stage sees only these: the mesh fuses them, the depth stage's viewpoints
(hence ``viewpoints.parquet``, the pose graph and every count) hold only them, and only they are
tagged. ``keyframes=auto`` thins sequences and never unordered photo sets; ``false`` keeps every
frame. Writes ``keyframes.json``: the decision and why, the rule, the keyframe ids and every
dropped frame with the keyframe that covers it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.mapdir.atomic import write_json_atomic
from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import KeyframesOptions

UPSTREAM = ("ingest", "poses")
RECORD_FILE = "keyframes.json"
LOAD_THREADS = 4  # depth images decode in threads (PIL releases the GIL)


@dataclass(frozen=True)
class Outputs(StageOutputs):
    record_json: Path = stage_file(RECORD_FILE)

    def keyframe_ids(self) -> list[str]:
        return [str(v) for v in self.record()["keyframe_ids"]]

    def select(self, viewpoints):
        """The rows of a viewpoint table (of the poses stage) that are keyframes, in order."""
        keep = set(self.keyframe_ids())
        return viewpoints.select(np.array([str(v) in keep for v in viewpoints.viewpoint_id], dtype=bool))


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def enabled(options: KeyframesOptions, frames) -> tuple[bool, str]:
    """Whether keyframes are selected, and why (the manifest's ``keyframes.why``)."""
    from tagmap.keyframes import sequence_kind

    if options.keyframes != "auto":
        return options.keyframes == "true", f"--keyframes {options.keyframes}"
    sequence, why = sequence_kind(frames)
    return sequence, f"auto: {why}"


def frame_views(frames, viewpoints, sfm_points: Mapping[str, np.ndarray] | None) -> list:
    """What the selector needs per viewpoint: pose, intrinsics and a depth grid (sensor depth)
    or the SfM points it observes (camera frame)."""
    from concurrent.futures import ThreadPoolExecutor

    from tagmap.depth import load_depth_m
    from tagmap.keyframes import FrameView, depth_samples

    ids = [str(v) for v in viewpoints.viewpoint_id]
    depth_paths = [frames.by_id(v).depth_path for v in ids]

    def grid(path: str | None) -> np.ndarray | None:
        return None if path is None else depth_samples(load_depth_m(path, frames.depth_scale, frames.depth_max_m))

    with ThreadPoolExecutor(max_workers=LOAD_THREADS) as pool:
        grids = list(pool.map(grid, depth_paths))
    views = []
    for i, vid in enumerate(ids):
        T = viewpoints.T_world_cam[i]
        points = None
        if grids[i] is None and sfm_points is not None and len(sfm_points.get(vid, ())):
            world = np.asarray(sfm_points[vid], dtype=np.float64).reshape(-1, 3)
            T_cam_world = np.linalg.inv(T)
            points = world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        views.append(FrameView(vid, T, viewpoints[i].intrinsics, depth=grids[i], points=points))
    return views


def run(options: KeyframesOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from tagmap.keyframes import KeyframeRule, select_keyframes

    frames = inputs["ingest"].frames()
    viewpoints = inputs["poses"].viewpoints()
    ids = [str(v) for v in viewpoints.viewpoint_id]
    on, why = enabled(options, frames)
    rule = KeyframeRule(
        float(options.keyframe_max_translation_m),
        float(options.keyframe_max_rotation_deg),
        float(options.keyframe_min_overlap),
    )
    record: dict[str, Any] = {"enabled": on, "why": why, "n_frames": len(ids)}
    if on:
        _, sfm_points = inputs["poses"].sfm_points()
        selection = select_keyframes(frame_views(frames, viewpoints, sfm_points), rule)
        dropped = selection.dropped()
        record.update(
            rule.to_dict(),
            n_keyframes=selection.n_keyframes,
            n_dropped=len(dropped),
            reasons=selection.reasons(),
            keyframe_ids=selection.keyframe_ids,
            dropped=dropped,
        )
        context.note(
            f"keyframes: {selection.n_keyframes} of {len(ids)} frames ({why}); "
            f"{len(dropped)} covered by a keyframe are left out",
            n_keyframes=selection.n_keyframes,
            n_frames=len(ids),
        )
    else:
        record.update(n_keyframes=len(ids), n_dropped=0, reasons={}, keyframe_ids=ids, dropped=[])
        context.note(f"keyframes off ({why}): every frame is kept")
    write_json_atomic(out_dir / RECORD_FILE, record)
    summary = {k: record[k] for k in ("enabled", "n_frames", "n_keyframes", "n_dropped")}
    return Outputs.at(out_dir, summary)
