"""Stage 3, mesh: ``mesh.ply`` in the metric world frame (open3d TSDF fusion of the keyframes'
depth, else Poisson on the SfM points, coloured by them; for given poses without depth and with too
few triangulated points, the views' far planes, ``method: far_planes``); an empty mesh fails the
stage."""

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
    from tagmap.depth import DEFAULT_FAR_M
    from tagmap.mesh import POISSON_MIN_POINTS, build_mesh, far_plane_mesh, write_mesh_atomic

    frames = inputs["ingest"].frames()
    viewpoints = inputs["keyframes"].select(inputs["poses"].viewpoints())
    sfm_points, _ = inputs["poses"].sfm_points()
    ids = [str(v) for v in viewpoints.viewpoint_id]
    sub = frames.with_frames([frames.by_id(v) for v in ids])
    poses = {vid: viewpoints.T_world_cam[i] for i, vid in enumerate(ids)}
    intr = {vid: viewpoints[i].intrinsics for i, vid in enumerate(ids)}
    points = viewers = rgb = None
    if sfm_points is not None and len(sfm_points.get("points", ())):
        points, viewers, rgb = sfm_points["points"], sfm_points["viewers"], sfm_points.get("rgb")
    method = "tsdf" if sub.has_depth else "poisson"
    if not sub.has_depth and (points is None or len(points) < POISSON_MIN_POINTS) and frames.has_poses:
        # given poses, no depth, too few triangulated points: the views' far planes stand in
        method = "far_planes"
        mesh = far_plane_mesh(poses, intr, DEFAULT_FAR_M)
        context.note(
            f"mesh: {0 if points is None else len(points)} points are too few to mesh; the views' far planes at "
            f"{DEFAULT_FAR_M:g} m stand in (docs/inputs.md)"
        )
    else:
        mesh = build_mesh(
            sub,
            poses,
            intr,
            points_xyz=points,
            viewer_centers=viewers,
            points_rgb=rgb,
            voxel_size_m=options.mesh_voxel_m,
            depth_max_m=options.mesh_depth_max_m,  # None: the frames' cap, else 5 m
            poisson_depth=options.mesh_poisson_depth,
        )
    write_mesh_atomic(mesh, out_dir / MESH_FILE)
    summary = {
        "n_vertices": len(mesh.vertices),
        "n_triangles": len(mesh.triangles),
        "method": method,
    }
    return Outputs.at(out_dir, summary)
