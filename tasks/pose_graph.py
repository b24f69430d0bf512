"""Stage 7 task: the pose graph over the kept viewpoints."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.depth_filter import DepthFilter
from tasks.mesh import Mesh


class PoseGraph(StageTask):
    """Nodes at kept camera centres, edges within ``graph_radius_m`` that do not cross the mesh.

    It reads the depth stage (kept flags), not the tags, so re-tagging does not rebuild it.
    """

    stage = "pose_graph"
    upstream = (DepthFilter, Mesh)

    def build(self, tmp: Path) -> dict[str, Any]:
        from tagmap.tag_map import TagMap

        viewpoints = build.read_depth_viewpoints(self.input_path("depth"))
        kept = viewpoints.select(viewpoints.kept)
        mesh = build.read_mesh(self.input_path("mesh"))
        return build.run_pose_graph(TagMap(kept), mesh, tmp, {"radius_m": self.graph_radius_m})
