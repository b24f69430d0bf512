"""Stage 7, pose graph: nodes at the kept viewpoints' camera centres, edges within
``graph_radius_m`` whose segment does not cross the mesh. It reads the depth stage (kept flags)
and the mesh, not the tags, so re-tagging does not rebuild it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagmap.mapdir.atomic import write_json_atomic
from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import PoseGraphOptions

UPSTREAM = ("depth", "mesh")
NODES_FILE = "pose_graph_nodes.stage.parquet"  # not the published names
EDGES_FILE = "pose_graph_edges.stage.parquet"
RECORD_FILE = "pose_graph.json"


@dataclass(frozen=True)
class Outputs(StageOutputs):
    nodes_parquet: Path = stage_file(NODES_FILE)
    edges_parquet: Path = stage_file(EDGES_FILE)
    record_json: Path = stage_file(RECORD_FILE)


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: PoseGraphOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from tagmap.mapdir.artifacts import write_table
    from tagmap.posegraph import build_pose_graph

    viewpoints = inputs["depth"].viewpoints()
    kept = viewpoints.select(viewpoints.kept)
    mesh = inputs["mesh"].mesh()
    nodes, edges, info = build_pose_graph(kept, mesh, radius_m=float(options.graph_radius_m))
    write_table(out_dir / NODES_FILE, nodes, "pose_graph_nodes")
    write_table(out_dir / EDGES_FILE, edges, "pose_graph_edges")
    info = dict(info or {})
    write_json_atomic(out_dir / RECORD_FILE, info)
    return Outputs.at(out_dir, info)
