"""What an export holds (``ExportContent``, gathered from a map by ``gather``) and its colours:
the one piece the PLY / Rerun writers (``tagmap.viz.export``) and the GLB writer
(``tagmap.viz.gltf``) share, so neither imports the other's module for it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from tagmap.viz.scene import FRUSTUM_DEPTH_M, AskResult, MapScene, MeshArrays, Proposal, frustum_corners, votes_rgb

KIND_BOX, KIND_FRUSTUM, KIND_GRAPH, KIND_PATH = 0, 1, 2, 3
FRUSTUM_RGB = (31, 119, 180)
GRAPH_RGB = (44, 160, 44)
PATH_RGB = (255, 0, 255)
MESH_RGB = (180, 180, 180)


@dataclass
class ExportContent:
    boxes: list[tuple[Proposal, tuple[int, int, int]]]
    frustum_rows: np.ndarray
    frusta: np.ndarray  # (k, 5, 3)
    frustum_ids: list[str]
    graph: tuple[np.ndarray, np.ndarray] | None
    path: np.ndarray | None
    goal: dict | None
    mesh: MeshArrays | None
    up: tuple[float, float, float]
    notes: list[str] = field(default_factory=list)


def gather(
    scene: MapScene,
    tags: Sequence[str] = (),
    ask: AskResult | None = None,
    with_mesh: bool = True,
    max_triangles: int | None = None,
    frustum_depth_m: float = FRUSTUM_DEPTH_M,
    progress: bool = False,
) -> ExportContent:
    wanted = [scene.require_tag(t) for t in tags]
    props = scene.all_proposals(wanted or None, progress=progress)
    boxes: list[tuple[Proposal, tuple[int, int, int]]] = []
    for tag in wanted or list(props):
        plist = props.get(tag, [])
        if not plist:
            continue
        lo, hi = min(p.votes for p in plist), max(p.votes for p in plist)
        boxes.extend((p, votes_rgb(p.votes, lo, hi)) for p in plist)
    vt = scene.viewpoints
    if wanted:
        rows = sorted({int(r) for t in wanted for r in scene.tag_map.observations(t).rows})
    else:
        rows = np.flatnonzero(vt.kept).tolist()
    rows_a = np.asarray(rows, dtype=np.int64)
    mesh = scene.mesh_arrays(max_triangles) if with_mesh else None
    content = ExportContent(
        boxes=boxes,
        frustum_rows=rows_a,
        frusta=frustum_corners(vt, rows_a, frustum_depth_m),
        frustum_ids=[str(vt.viewpoint_id[r]) for r in rows_a],
        graph=scene.pose_graph(),
        path=None if ask is None else ask.path_points,
        goal=None if ask is None else ask.goal,
        mesh=mesh,
        up=scene.world_up().vector,
    )
    if with_mesh and mesh is None:
        content.notes.append("the map has no mesh.ply: exported without a mesh")
    return content
