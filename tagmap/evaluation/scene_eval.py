"""Evaluate one map's proposals against one scene's ground truth (paper section 4.2).

For each class of the chosen kind, the proposals of every tag that maps to the class form the
class's proposal set; P2E / E2P follow (``metrics.py``) on the scene's grid graph
(``grid_graph.py``) with nodes assigned by the paper's rules (``assignment.py``). Every constant
of these steps comes from one ``protocol.EvalProtocol`` (default ``authors``, the rules of the
authors' evaluation code; ``tagmap`` is this project's earlier protocol).

Only the classes labelled in the scene are scored there (as the authors' loop over the scene's
labels does), so a tag with proposals but no labelled instance adds no false positives.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from tagmap.evaluation.assignment import assign_labels, assign_proposals
from tagmap.evaluation.grid_graph import GridGraph, build_grid_graph
from tagmap.evaluation.ground_truth import GroundTruth
from tagmap.evaluation.metrics import ClassDistances, class_distances
from tagmap.evaluation.protocol import DEFAULT_PROTOCOL, EvalProtocol, get_protocol

BOX_COLUMNS = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
_GRAPH_CACHE: dict[tuple, GridGraph] = {}


def build_protocol_graph(geometry, protocol: EvalProtocol, within_boxes: np.ndarray | None = None) -> GridGraph:
    """The grid graph of ``geometry`` with the protocol's lattice, inside test and edges."""
    graph = build_grid_graph(
        geometry,
        spacing=protocol.spacing_m,
        k=protocol.inside_k,
        max_mean_distance_m=protocol.inside_max_mean_distance_m,
        connectivity=protocol.connectivity,
        within_boxes=within_boxes,
        largest_component=protocol.largest_component,
        edge_length=protocol.edge_length,
        inside_rule=protocol.inside_rule,
        min_mean_dot_m=protocol.inside_min_mean_dot_m,
        min_fraction=protocol.inside_min_fraction,
        lattice_origin=protocol.lattice_origin,
        outer_pad_m=protocol.lattice_outer_pad_m,
        line_end_tolerance_m=protocol.line_end_tolerance_m,
    )
    graph.key = protocol.grid_key()
    return graph


def grid_graph_for(gt: GroundTruth, protocol: EvalProtocol | str = DEFAULT_PROTOCOL) -> GridGraph:
    """The scene's grid graph for a protocol (cached per ground-truth source and the protocol's
    grid constants within the process)."""
    protocol = get_protocol(protocol)
    key = (gt.source or gt.name, protocol.grid_key())
    if key not in _GRAPH_CACHE:
        _GRAPH_CACHE[key] = build_protocol_graph(gt.geometry, protocol, gt.within_boxes)
    return _GRAPH_CACHE[key]


@dataclass
class SceneEvaluation:
    kind: str
    per_class: dict[str, ClassDistances]
    graph_nodes: int
    graph_edges: int
    protocol: EvalProtocol | None = None


def proposal_boxes(proposals: pa.Table) -> np.ndarray:
    if proposals.num_rows == 0:
        return np.zeros((0, 6))
    return np.stack([proposals.column(c).to_numpy(zero_copy_only=False) for c in BOX_COLUMNS], axis=1).astype(
        np.float64
    )


def evaluate_scene(
    gt: GroundTruth,
    proposals: pa.Table,
    kind: str = "objects",
    graph: GridGraph | None = None,
    extra_classes: Sequence[str] = (),
    protocol: EvalProtocol | str = DEFAULT_PROTOCOL,
) -> SceneEvaluation:
    """P2E / E2P per class of ``kind`` ("objects" | "regions") under ``protocol``.

    The evaluated classes are the scene's labelled classes of that kind plus ``extra_classes``
    (a class with proposals but no instance in the scene gets P2E = inf for them under the
    ``tagmap`` rule, none under the authors'). ``graph``: the scene's grid graph, built for the
    same protocol (``grid_graph_for``); a graph built with other grid constants is refused."""
    protocol = get_protocol(protocol)
    if graph is None:
        graph = grid_graph_for(gt, protocol)
    elif graph.key is not None and graph.key != protocol.grid_key():
        raise ValueError(
            f"the grid graph was built for other grid constants than protocol {protocol.name!r}; "
            "build it with grid_graph_for(gt, protocol)"
        )
    labels = gt.of_kind(kind)
    classes = sorted({lab.class_name for lab in labels} | set(extra_classes))
    tags = proposals.column("tag").to_pylist() if proposals.num_rows else []
    pids = proposals.column("proposal_id").to_pylist() if proposals.num_rows else []
    # only proposals whose tag counts for some evaluated class are assigned
    wanted_tags = set().union(*(gt.tags_for(c) for c in classes)) if classes else set()
    rows = [i for i, t in enumerate(tags) if t in wanted_tags]
    boxes = proposal_boxes(proposals)[rows] if rows else np.zeros((0, 6))
    prop_nodes = dict(
        zip(
            rows,
            assign_proposals(
                graph,
                boxes,
                delta=protocol.proposal_pad_m,
                fallback=protocol.proposal_fallback,
                min_extent_factor=protocol.proposal_min_extent_factor,
            ),
        )
    )
    label_boxes = np.array([lab.box for lab in labels], dtype=np.float64).reshape(-1, 6)
    label_nodes = assign_labels(
        graph, label_boxes, [lab.kind for lab in labels], object_delta=protocol.object_label_inflation_m
    )
    per_class: dict[str, ClassDistances] = {}
    for cls in classes:
        cls_tags = gt.tags_for(cls)
        p_rows = [i for i in rows if tags[i] in cls_tags]
        l_idx = [j for j, lab in enumerate(labels) if lab.class_name == cls]
        per_class[cls] = class_distances(
            graph,
            cls,
            proposal_nodes=[prop_nodes[i] for i in p_rows],
            instance_nodes=[label_nodes[j] for j in l_idx],
            proposal_ids=[pids[i] for i in p_rows],
            instance_ids=[labels[j].id for j in l_idx],
            unreachable=protocol.unreachable_nodes,
            no_proposals=protocol.class_without_proposals,
            no_gt_nodes=protocol.class_without_gt_nodes,
        )
    return SceneEvaluation(kind, per_class, len(graph), graph.n_edges, protocol)


def load_or_localize_proposals(map_dir: str | Path, params=None) -> pa.Table:
    """``proposals.parquet`` of the map directory (``params`` None), or every tag of its tag map
    localized now with ``params`` (None and no proposals.parquet: the parameters the map's
    manifest records, as ``TagMapTools`` and ``tagmap localize`` use them)."""
    from tagmap.mapdir import artifacts

    d = Path(map_dir)
    if params is None and (d / artifacts.PROPOSALS_FILE).is_file():
        return artifacts.read_proposals(d / artifacts.PROPOSALS_FILE)
    from tagmap.localization import localize_all
    from tagmap.tools import map_localization_options

    tm = artifacts.load_map(d)
    return localize_all(tm, params or map_localization_options(d), progress=True)
