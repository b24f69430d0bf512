"""Assigning grid-graph nodes to proposals and to labelled instances (paper, appendix algorithms
"Assign Grid Graph Nodes to an Instance Proposal / a Labeled Object Instance / a Labeled Region
Instance").

- A proposal takes the nodes inside its box. When there are none, a fallback picks nearby nodes:
  ``"voxel"`` (the authors' code, protocol ``authors``): the box's extent on each axis is raised
  to at least ``min_extent_factor`` x spacing (their ``MAGIC_EXTENT_SCALING_CONSTANT``, 2 x 1.414,
  so 1.414 m at 0.5 m; longer axes stay as they are) about its centre, and of the nodes inside
  that box it takes those whose nearest point of the original box lies in the node's own voxel
  (infinity norm at most spacing / 2) and is seen along a free line; ``"pad"`` (protocol
  ``tagmap``): the box is inflated by ``delta`` (default: the grid spacing, so the inflated box is
  wider than the space between nodes) and it takes the nodes of the inflated box that see the
  box's nearest point along a free line (up to about 0.87 m away).
- An object label takes the nodes inside its box plus the nodes within ``delta`` = 1 m
  (Euclidean distance to the box, the Habitat ObjectNav success radius) that see the box's
  nearest point along a free line.
- A region label takes the nodes inside its box.

All boxes of one call are handled together: one (boxes x nodes) containment test and one batched
line-of-sight query.
"""

from __future__ import annotations

import numpy as np

from tagmap.evaluation.grid_graph import GridGraph

OBJECT_LABEL_INFLATION_M = 1.0
PROPOSAL_FALLBACKS = ("pad", "voxel")


def _as_boxes(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    if np.any(boxes[:, 3:] < boxes[:, :3]):
        raise ValueError("a box has max < min")
    return boxes


def inside_mask(nodes: np.ndarray, boxes: np.ndarray, pad: float = 0.0) -> np.ndarray:
    """(B, N) True where node n lies inside box b grown by ``pad`` on every side (closed box)."""
    boxes = _as_boxes(boxes)
    lo = boxes[:, None, :3] - pad
    hi = boxes[:, None, 3:] + pad
    p = np.asarray(nodes, dtype=np.float64)[None, :, :]
    return np.asarray(np.all((p >= lo) & (p <= hi), axis=2))


def nearest_box_points(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Nearest point of box[i] to point[i] (the point itself when inside)."""
    boxes = _as_boxes(boxes)
    return np.clip(np.asarray(points, dtype=np.float64), boxes[:, :3], boxes[:, 3:])


def _visible_candidates(graph: GridGraph, boxes: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Filter a (B, N) candidate mask to nodes with a free line to their box's nearest point."""
    b_idx, n_idx = np.nonzero(candidates)
    keep = np.zeros_like(candidates)
    if len(b_idx) == 0:
        return keep
    targets = nearest_box_points(graph.nodes[n_idx], boxes[b_idx])
    free = graph.segments_free(graph.nodes[n_idx], targets)
    keep[b_idx[free], n_idx[free]] = True
    return keep


def _split(mask: np.ndarray) -> list[np.ndarray]:
    return [np.flatnonzero(row) for row in mask]


def assign_proposals(
    graph: GridGraph,
    boxes: np.ndarray,
    delta: float | None = None,
    fallback: str = "pad",
    min_extent_factor: float = 2 * 1.414,
) -> list[np.ndarray]:
    """Node indices of each proposal box (empty array: the proposal is skipped).

    ``fallback`` for a box with no node inside: ``"pad"`` (``delta``, default the spacing) or
    ``"voxel"`` (``min_extent_factor``), see the module docstring."""
    if fallback not in PROPOSAL_FALLBACKS:
        raise ValueError(f"fallback must be one of {PROPOSAL_FALLBACKS}")
    boxes = _as_boxes(boxes)
    if len(boxes) == 0:
        return []
    inside = inside_mask(graph.nodes, boxes)
    empty = ~inside.any(axis=1)
    if empty.any():
        if fallback == "pad":
            delta = graph.spacing if delta is None else float(delta)
            inflated = inside_mask(graph.nodes, boxes[empty], pad=delta)
            inside[empty] = _visible_candidates(graph, boxes[empty], inflated)
        else:
            inside[empty] = _own_voxel_candidates(graph, boxes[empty], min_extent_factor)
    return _split(inside)


def _own_voxel_candidates(graph: GridGraph, boxes: np.ndarray, min_extent_factor: float) -> np.ndarray:
    """The authors' fallback: (B, N) nodes of the box enlarged to ``min_extent_factor`` x spacing
    per axis whose nearest box point is inside their own voxel and seen along a free line."""
    centre = (boxes[:, :3] + boxes[:, 3:]) / 2.0
    half = np.maximum(boxes[:, 3:] - boxes[:, :3], min_extent_factor * graph.spacing) / 2.0
    candidates = inside_mask(graph.nodes, np.concatenate([centre - half, centre + half], axis=1))
    b_idx, n_idx = np.nonzero(candidates)
    keep = np.zeros_like(candidates)
    if len(b_idx) == 0:
        return keep
    nodes = graph.nodes[n_idx]
    targets = nearest_box_points(nodes, boxes[b_idx])
    own_voxel = np.abs(nodes - targets).max(axis=1) <= graph.spacing / 2.0
    b_idx, n_idx, nodes, targets = b_idx[own_voxel], n_idx[own_voxel], nodes[own_voxel], targets[own_voxel]
    free = graph.segments_free(nodes, targets)
    keep[b_idx[free], n_idx[free]] = True
    return keep


def assign_object_labels(
    graph: GridGraph, boxes: np.ndarray, delta: float = OBJECT_LABEL_INFLATION_M
) -> list[np.ndarray]:
    """Node indices of each object label: inside the box, or within ``delta`` metres of it with a
    free line to its nearest point."""
    boxes = _as_boxes(boxes)
    if len(boxes) == 0:
        return []
    inside = inside_mask(graph.nodes, boxes)
    ring = inside_mask(graph.nodes, boxes, pad=delta) & ~inside
    b_idx, n_idx = np.nonzero(ring)
    near = np.linalg.norm(graph.nodes[n_idx] - nearest_box_points(graph.nodes[n_idx], boxes[b_idx]), axis=1) <= delta
    ring[:] = False
    ring[b_idx[near], n_idx[near]] = True
    return _split(inside | _visible_candidates(graph, boxes, ring))


def assign_region_labels(graph: GridGraph, boxes: np.ndarray) -> list[np.ndarray]:
    """Node indices of each region label: the nodes inside its box."""
    boxes = _as_boxes(boxes)
    if len(boxes) == 0:
        return []
    return _split(inside_mask(graph.nodes, boxes))


def assign_labels(
    graph: GridGraph, boxes: np.ndarray, kinds: list[str] | np.ndarray, object_delta: float = OBJECT_LABEL_INFLATION_M
) -> list[np.ndarray]:
    """Node indices per label, by its kind (``"object"`` or ``"region"``)."""
    boxes = _as_boxes(boxes)
    kinds = np.asarray(kinds, dtype=object)
    out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(boxes)
    for kind, fn in (
        ("object", lambda b: assign_object_labels(graph, b, object_delta)),
        ("region", lambda b: assign_region_labels(graph, b)),
    ):
        rows = np.flatnonzero(kinds == kind)
        if len(rows):
            for r, nodes in zip(rows, fn(boxes[rows])):
                out[r] = nodes
    unknown = set(kinds.tolist()) - {"object", "region"}
    if unknown:
        raise ValueError(f"unknown label kinds {sorted(unknown)}")
    return out
