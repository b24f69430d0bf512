"""Stage 3, mesh: ``mesh.ply`` in the metric world frame (open3d TSDF fusion of the keyframes'
depth, else Poisson on the SfM points); an empty mesh fails the stage."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import MeshOptions

UPSTREAM = ("ingest", "poses", "keyframes")
MESH_FILE = "mesh.stage.ply"  # not the published name


@dataclass(frozen=True)
class Outputs(StageOutputs):
    mesh_ply: Path = stage_file(MESH_FILE)

    def mesh(self):
        from tagmap.mesh import read_mesh

        return read_mesh(self.mesh_ply)


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: MeshOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from tagmap.mesh import build_mesh, write_mesh_atomic

    frames = inputs["ingest"].frames()
    viewpoints = inputs["keyframes"].select(inputs["poses"].viewpoints())
    sfm_points, _ = inputs["poses"].sfm_points()
    ids = [str(v) for v in viewpoints.viewpoint_id]
    sub = frames.with_frames([frames.by_id(v) for v in ids])
    poses = {vid: viewpoints.T_world_cam[i] for i, vid in enumerate(ids)}
    intr = {vid: viewpoints[i].intrinsics for i, vid in enumerate(ids)}
    points = viewers = None
    if sfm_points is not None and len(sfm_points.get("points", ())):
        points, viewers = sfm_points["points"], sfm_points["viewers"]
    mesh = build_mesh(
        sub,
        poses,
        intr,
        points_xyz=points,
        viewer_centers=viewers,
        voxel_size_m=options.mesh_voxel_m,
        depth_max_m=options.mesh_depth_max_m,  # None: the frames' cap, else 5 m
        poisson_depth=options.mesh_poisson_depth,
    )
    write_mesh_atomic(mesh, out_dir / MESH_FILE)
    summary = {
        "n_vertices": len(mesh.vertices),
        "n_triangles": len(mesh.triangles),
        "method": "tsdf" if sub.has_depth else "poisson",
    }
    return Outputs.at(out_dir, summary)
