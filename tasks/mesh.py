"""Stage 3 task: the scene mesh (open3d TSDF fusion of depth, else Poisson on SfM points)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.ingest import Ingest
from tasks.poses import Poses


class Mesh(StageTask):
    """``mesh.ply`` in the metric world frame; an empty mesh fails the stage."""

    stage = "mesh"
    upstream = (Ingest, Poses)

    def build(self, tmp: Path) -> dict[str, Any]:
        frames = build.read_frames(self.input_path("ingest"))
        viewpoints, _ = build.read_poses(self.input_path("poses"))
        points, _ = build.read_sfm_points(self.input_path("poses"))
        p = self.stage_param_values(self.stage)
        params = {
            "voxel_size_m": p["mesh_voxel_m"],
            "depth_max_m": p["mesh_depth_max_m"],
            "poisson_depth": p["mesh_poisson_depth"],
        }
        return build.run_mesh(frames, viewpoints, points, tmp, params)
