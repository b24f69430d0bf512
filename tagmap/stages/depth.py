"""Stage 4, depth: per-viewpoint depth statistics (sensor, else a mesh raycast, else SfM points),
the far plane = 80th percentile (capped by ``far_cap_m``), the depth filter (mean or median
under ``min_depth_m``), and each viewpoint's surface grid (``depth_grid``, ``tagmap.surface``:
from sensor depth or the mesh raycast, never from SfM points; null where neither exists)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.mapdir.atomic import write_json_atomic
from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import DepthOptions

UPSTREAM = ("ingest", "poses", "mesh", "keyframes")
VIEWPOINTS_FILE = "viewpoints.stage.parquet"  # never mistaken for the published file
RECORD_FILE = "depth.json"


@dataclass(frozen=True)
class Outputs(StageOutputs):
    viewpoints_parquet: Path = stage_file(VIEWPOINTS_FILE)
    record_json: Path = stage_file(RECORD_FILE)

    def viewpoints(self):
        from tagmap.mapdir.artifacts import read_viewpoints

        return read_viewpoints(self.viewpoints_parquet)


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: DepthOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from dataclasses import replace

    from tagmap.depth import DEFAULT_FAR_M, viewpoint_depth_stats
    from tagmap.filters import depth_filter_arrays
    from tagmap.mapdir.artifacts import write_viewpoints
    from tagmap.surface import GridLayout

    frames = inputs["ingest"].frames()
    viewpoints = inputs["keyframes"].select(inputs["poses"].viewpoints())  # frames left out are not viewpoints
    _, sfm_points = inputs["poses"].sfm_points()
    stand_in = inputs["mesh"].summary.get("method") == "far_planes"  # no geometry to raycast
    mesh = None if frames.has_depth or stand_in else inputs["mesh"].mesh()
    ids = [str(v) for v in viewpoints.viewpoint_id]
    poses = {vid: viewpoints.T_world_cam[i] for i, vid in enumerate(ids)}
    intr = {vid: viewpoints[i].intrinsics for i, vid in enumerate(ids)}
    sub = frames.with_frames([frames.by_id(vid) for vid in ids])
    layout = GridLayout.from_spec(options.depth_grid)
    stats = viewpoint_depth_stats(
        sub,
        poses,
        intr,
        mesh=mesh,
        sfm_points=sfm_points,
        far_cap_m=float(options.far_cap_m),
        progress=True,
        grid_layout=layout,
        holes=options.depth_holes,
    )
    unknown = np.array([stats[v].source == "none" and frames.has_poses for v in ids], dtype=bool)
    for v, none in zip(ids, unknown):
        if none:  # posed, but no sensor depth, mesh or points: the documented default far plane
            stats[v] = replace(stats[v], source="default_far", far_m=min(DEFAULT_FAR_M, float(options.far_cap_m)))
    mean = np.array([stats[v].mean for v in ids], dtype=np.float64)
    median = np.array([stats[v].median for v in ids], dtype=np.float64)
    vt = viewpoints.select(np.arange(len(ids)))
    vt.depth_mean_m[:] = mean
    vt.depth_median_m[:] = median
    vt.depth_p80_m[:] = np.array([stats[v].p80 for v in ids], dtype=np.float64)
    vt.far_m[:] = np.array([stats[v].far_m for v in ids], dtype=np.float64)
    vt.depth_grid[:] = [stats[v].depth_grid for v in ids]
    if options.depth_filter:
        kept, reasons = depth_filter_arrays(mean, median, min_depth_m=float(options.min_depth_m))
        kept = kept | unknown  # nothing to judge: a view of unknown depth stays
        reasons = [None if u else r for r, u in zip(reasons, unknown)]
    else:
        kept, reasons = np.ones(len(ids), dtype=bool), [None] * len(ids)
    vt.kept[:] = kept
    vt.filter_reason[:] = np.array(reasons, dtype=object)
    write_viewpoints(out_dir / VIEWPOINTS_FILE, vt)
    sources = {v: stats[v].source for v in ids}
    record = {
        "n_viewpoints": len(ids),
        "n_kept": int(kept.sum()),
        "sources": sorted(set(sources.values())),
        "source_by_viewpoint": sources,
        "depth_grid": options.depth_grid,
        "n_grids": sum(stats[v].depth_grid is not None for v in ids),
    }
    if unknown.any():
        record["default_far_m"] = min(DEFAULT_FAR_M, float(options.far_cap_m))
        context.note(
            f"depth: {int(unknown.sum())}/{len(ids)} views have no depth (no sensor depth, mesh or points); "
            f"far plane {record['default_far_m']:g} m (the default)"
        )
    write_json_atomic(out_dir / RECORD_FILE, record)
    summary: dict[str, Any] = {
        k: record[k] for k in ("n_viewpoints", "n_kept", "sources", "n_grids", "default_far_m") if k in record
    }
    return Outputs.at(out_dir, summary)
