"""Stage 4 task: per-viewpoint depth statistics, far planes and the depth filter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.ingest import Ingest
from tasks.mesh import Mesh
from tasks.poses import Poses


class DepthFilter(StageTask):
    """Viewpoints with depth mean / median / p80 (sensor, mesh raycast or SfM points) and kept flags."""

    stage = "depth"
    upstream = (Ingest, Poses, Mesh)

    def build(self, tmp: Path) -> dict[str, Any]:
        frames = build.read_frames(self.input_path("ingest"))
        viewpoints, _ = build.read_poses(self.input_path("poses"))
        _, by_frame = build.read_sfm_points(self.input_path("poses"))
        mesh = None
        if not frames.has_depth:
            mesh = build.read_mesh(self.input_path("mesh"))
        record = build.run_depth_filter(frames, viewpoints, mesh, by_frame, tmp, self.stage_param_values(self.stage))
        return {k: record[k] for k in ("n_viewpoints", "n_kept", "sources")}
