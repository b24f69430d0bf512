"""Stage 7, pose graph: nodes at the kept viewpoints' camera centres, edges within
``graph_radius_m`` whose segment does not cross the mesh. It reads the depth stage (kept flags)
and the mesh, not the tags, so re-tagging does not rebuild it."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagmap.atomic import write_json_atomic
from tagmap.stages import StageContext, recorded_summary
from tagmap.stages.options import PoseGraphOptions

UPSTREAM = ("depth", "mesh")
NODES_FILE = "pose_graph_nodes.parquet"
EDGES_FILE = "pose_graph_edges.parquet"
RECORD_FILE = "pose_graph.json"


@dataclass(frozen=True)
class Outputs:
    stage_dir: Path
    nodes_parquet: Path
    edges_parquet: Path
    record_json: Path
    summary: dict[str, Any] = field(default_factory=dict, compare=False)

    def record(self) -> dict[str, Any]:
        return json.loads(self.record_json.read_text())


def read(stage_dir: Path) -> Outputs:
    d = Path(stage_dir)
    return Outputs(d, d / NODES_FILE, d / EDGES_FILE, d / RECORD_FILE, recorded_summary(d))


def run(options: PoseGraphOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from tagmap.artifacts import write_pose_graph
    from tagmap.posegraph import build_pose_graph

    viewpoints = inputs["depth"].viewpoints()
    kept = viewpoints.select(viewpoints.kept)
    mesh = inputs["mesh"].mesh()
    nodes, edges, info = build_pose_graph(kept, mesh, radius_m=float(options.graph_radius_m))
    write_pose_graph(out_dir, nodes, edges)
    info = dict(info or {})
    write_json_atomic(out_dir / RECORD_FILE, info)
    return dataclasses.replace(read(out_dir), summary=info)
