"""Evaluate one map's proposals against one scene's ground truth (paper section 4.2).

For each class of the chosen kind, the proposals of every tag that maps to the class form the
class's proposal set; P2E / E2P follow (``metrics.py``) on the scene's grid graph
(``grid_graph.py``) with nodes assigned by the paper's rules (``assignment.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from tagmap.evaluation.assignment import assign_labels, assign_proposals
from tagmap.evaluation.ground_truth import GroundTruth
from tagmap.evaluation.grid_graph import GridGraph, build_grid_graph
from tagmap.evaluation.metrics import ClassDistances, class_distances

BOX_COLUMNS = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
_GRAPH_CACHE: dict[tuple[str, float], GridGraph] = {}


def grid_graph_for(gt: GroundTruth, spacing: float = 0.5) -> GridGraph:
    """The scene's grid graph (cached per ground-truth source and spacing within the process)."""
    key = (gt.source or gt.name, float(spacing))
    if key not in _GRAPH_CACHE:
        _GRAPH_CACHE[key] = build_grid_graph(gt.geometry, spacing=spacing, within_boxes=gt.within_boxes)
    return _GRAPH_CACHE[key]


@dataclass
class SceneEvaluation:
    kind: str
    per_class: dict[str, ClassDistances]
    graph_nodes: int
    graph_edges: int


def proposal_boxes(proposals: pa.Table) -> np.ndarray:
    if proposals.num_rows == 0:
        return np.zeros((0, 6))
    return np.stack([proposals.column(c).to_numpy(zero_copy_only=False) for c in BOX_COLUMNS], axis=1).astype(np.float64)


def evaluate_scene(gt: GroundTruth, proposals: pa.Table, kind: str = "objects",
                   graph: GridGraph | None = None, extra_classes: Sequence[str] = ()) -> SceneEvaluation:
    """P2E / E2P per class of ``kind`` ("objects" | "regions").

    The evaluated classes are the scene's labelled classes of that kind plus ``extra_classes``
    (a class with proposals but no instance in the scene gets P2E = inf for them)."""
    graph = graph or grid_graph_for(gt)
    labels = gt.of_kind(kind)
    classes = sorted({lab.class_name for lab in labels} | set(extra_classes))
    tags = proposals.column("tag").to_pylist() if proposals.num_rows else []
    pids = proposals.column("proposal_id").to_pylist() if proposals.num_rows else []
    # only proposals whose tag counts for some evaluated class are assigned
    wanted_tags = set().union(*(gt.tags_for(c) for c in classes)) if classes else set()
    rows = [i for i, t in enumerate(tags) if t in wanted_tags]
    boxes = proposal_boxes(proposals)[rows] if rows else np.zeros((0, 6))
    prop_nodes = dict(zip(rows, assign_proposals(graph, boxes)))
    label_boxes = np.array([lab.box for lab in labels], dtype=np.float64).reshape(-1, 6)
    label_nodes = assign_labels(graph, label_boxes, [lab.kind for lab in labels])
    per_class: dict[str, ClassDistances] = {}
    for cls in classes:
        cls_tags = gt.tags_for(cls)
        p_rows = [i for i in rows if tags[i] in cls_tags]
        l_idx = [j for j, lab in enumerate(labels) if lab.class_name == cls]
        per_class[cls] = class_distances(
            graph, cls,
            proposal_nodes=[prop_nodes[i] for i in p_rows],
            instance_nodes=[label_nodes[j] for j in l_idx],
            proposal_ids=[pids[i] for i in p_rows],
            instance_ids=[labels[j].id for j in l_idx],
        )
    return SceneEvaluation(kind, per_class, len(graph), graph.n_edges)


def load_or_localize_proposals(map_dir: str | Path, params=None) -> pa.Table:
    """``proposals.parquet`` of the map directory, or localize every tag of its tag map now."""
    from tagmap import artifacts

    d = Path(map_dir)
    if params is None and (d / artifacts.PROPOSALS_FILE).is_file():
        return artifacts.read_proposals(d / artifacts.PROPOSALS_FILE)
    from tagmap.localize import LocalizationParams, localize_all

    tm = artifacts.load_map(d)
    return localize_all(tm, params or LocalizationParams(), progress=True)
