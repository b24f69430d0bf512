"""P2E / E2P distances and precision / recall at thresholds (paper section 4, appendix C).

- P2E of a proposal: the mean over its nodes of the shortest-path distance to the nearest node of
  any instance of the proposal's class.
- E2P of an instance: the mean over its nodes of the shortest-path distance to the nearest node of
  any proposal of its class.
- Distances to a node set come from one multi-source Dijkstra (scipy's ``min_only=True``: one
  virtual source joined to every target), O(E log N) per set: no all-pairs table.
- A node that cannot reach the set has distance inf. ``unreachable="miss"`` (protocol
  ``tagmap``): the mean is inf, so its proposal / instance misses every threshold;
  ``"ignore"`` (the authors' code): the mean runs over the nodes that reach the set, inf only
  when none does. Proposals and instances with no nodes are skipped (NaN) and counted.
- Precision@t = share of (evaluated) proposals with P2E < t; recall@t = share of (evaluated)
  instances with E2P < t (``comparison="<="`` counts P2E = t too). A class with no proposals
  (or none with nodes): ``no_proposals="recall_zero"`` gives E2P = inf for its instances
  (recall 0), ``"drop"`` (the authors') E2P = NaN, so the class has no recall entry; it has no
  precision entry either way. A class whose instances have no node at all:
  ``no_gt_nodes="miss"`` gives its proposals P2E = inf, ``"skip"`` (the authors') NaN. Over
  several scenes, values are pooled per class and then averaged over classes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import dijkstra

from tagmap.evaluation.grid_graph import GridGraph

OBJECT_THRESHOLDS_M = (0.1, 0.5, 1.0, 2.0)
REGION_THRESHOLDS_M = (0.5, 1.0, 2.0, 3.0)


def thresholds_for(kind: str) -> tuple[float, ...]:
    if kind == "objects":
        return OBJECT_THRESHOLDS_M
    if kind == "regions":
        return REGION_THRESHOLDS_M
    raise ValueError(f"kind must be 'objects' or 'regions', not {kind!r}")


def distances_to_set(graph: GridGraph, targets: np.ndarray) -> np.ndarray:
    """(N,) shortest-path length from every node to the nearest node of ``targets`` (inf when
    unreachable or when ``targets`` is empty)."""
    targets = np.unique(np.asarray(targets, dtype=np.int64))
    if len(targets) == 0:
        return np.full(len(graph), np.inf)
    return dijkstra(graph.adjacency, directed=False, indices=targets, min_only=True)


UNREACHABLE_RULES = ("miss", "ignore")
NO_PROPOSAL_RULES = ("recall_zero", "drop")
NO_GT_NODE_RULES = ("miss", "skip")
COMPARISONS = ("<", "<=")


def mean_distance(dist: np.ndarray, node_sets: Sequence[np.ndarray], unreachable: str = "miss") -> np.ndarray:
    """Mean of ``dist`` over each node set (NaN for an empty set: skipped).

    ``unreachable="ignore"``: the mean over the finite values only (inf when there is none)."""
    if unreachable not in UNREACHABLE_RULES:
        raise ValueError(f"unreachable must be one of {UNREACHABLE_RULES}")
    out = np.full(len(node_sets), np.nan)
    for i, nodes in enumerate(node_sets):
        if len(nodes):
            d = dist[nodes]
            if unreachable == "ignore":
                finite = d[np.isfinite(d)]
                out[i] = finite.mean() if len(finite) else np.inf
            else:
                out[i] = d.mean()
    return out


@dataclass
class ClassDistances:
    """P2E of every proposal and E2P of every instance of one class (NaN = skipped)."""

    class_name: str
    p2e: np.ndarray = field(default_factory=lambda: np.zeros(0))
    e2p: np.ndarray = field(default_factory=lambda: np.zeros(0))
    proposal_ids: list[str] = field(default_factory=list)
    instance_ids: list[int] = field(default_factory=list)

    @property
    def skipped_proposals(self) -> int:
        return int(np.isnan(self.p2e).sum())

    @property
    def skipped_labels(self) -> int:
        return int(np.isnan(self.e2p).sum())

    def merged(self, other: ClassDistances) -> ClassDistances:
        return ClassDistances(
            self.class_name,
            np.concatenate([self.p2e, other.p2e]),
            np.concatenate([self.e2p, other.e2p]),
            self.proposal_ids + other.proposal_ids,
            self.instance_ids + other.instance_ids,
        )


def class_distances(
    graph: GridGraph,
    class_name: str,
    proposal_nodes: Sequence[np.ndarray],
    instance_nodes: Sequence[np.ndarray],
    proposal_ids: Sequence[str] = (),
    instance_ids: Sequence[int] = (),
    unreachable: str = "miss",
    no_proposals: str = "recall_zero",
    no_gt_nodes: str = "miss",
) -> ClassDistances:
    """P2E and E2P for one class of one scene, from the node sets already assigned.

    The defaults are protocol ``tagmap``; the authors' code is ``unreachable="ignore"``,
    ``no_proposals="drop"``, ``no_gt_nodes="skip"`` (module docstring)."""
    if no_proposals not in NO_PROPOSAL_RULES:
        raise ValueError(f"no_proposals must be one of {NO_PROPOSAL_RULES}")
    if no_gt_nodes not in NO_GT_NODE_RULES:
        raise ValueError(f"no_gt_nodes must be one of {NO_GT_NODE_RULES}")
    all_instance = (
        np.concatenate([np.asarray(n, np.int64) for n in instance_nodes]) if instance_nodes else np.zeros(0, np.int64)
    )
    all_proposal = (
        np.concatenate([np.asarray(n, np.int64) for n in proposal_nodes]) if proposal_nodes else np.zeros(0, np.int64)
    )
    if not len(proposal_nodes):
        p2e = np.zeros(0)
    elif len(all_instance) == 0 and no_gt_nodes == "skip":
        p2e = np.full(len(proposal_nodes), np.nan)
    else:
        p2e = mean_distance(distances_to_set(graph, all_instance), proposal_nodes, unreachable)
    if len(instance_nodes) and len(all_proposal):
        e2p = mean_distance(distances_to_set(graph, all_proposal), instance_nodes, unreachable)
    elif no_proposals == "drop":
        # no proposal (or none with nodes): E2P is undefined, the class has no recall entry
        e2p = np.full(len(instance_nodes), np.nan)
    else:
        # no proposal (or none with nodes): every evaluated instance misses every threshold
        e2p = np.array([np.inf if len(n) else np.nan for n in instance_nodes], dtype=np.float64)
    return ClassDistances(class_name, p2e, e2p, list(proposal_ids), list(instance_ids))


def pool(per_scene: Iterable[Mapping[str, ClassDistances]]) -> dict[str, ClassDistances]:
    """Pool the distances of several scenes per class."""
    pooled: dict[str, ClassDistances] = {}
    for scene in per_scene:
        for name, cd in scene.items():
            pooled[name] = pooled[name].merged(cd) if name in pooled else cd
    return dict(sorted(pooled.items()))


def _share_below(values: np.ndarray, t: float, comparison: str = "<") -> float | None:
    v = values[~np.isnan(values)]
    if len(v) == 0:
        return None
    return float(((v <= t) if comparison == "<=" else (v < t)).mean())


def precision_recall(
    per_class: Mapping[str, ClassDistances], thresholds: Sequence[float], comparison: str = "<"
) -> dict:
    """``{"precision": {t: {"mean", "per_class"}}, "recall": {...}, "counts": {...}}``.

    Threshold keys are strings of the metres ("1.0"). ``mean`` averages over the classes that
    have an entry (None when none has). ``comparison``: ``"<"`` (P2E / E2P under the threshold)
    or ``"<="``."""
    if comparison not in COMPARISONS:
        raise ValueError(f"comparison must be one of {COMPARISONS}")
    out: dict = {"precision": {}, "recall": {}}
    for t in thresholds:
        key = str(float(t))
        for metric, attr in (("precision", "p2e"), ("recall", "e2p")):
            values = {}
            for name, cd in per_class.items():
                v = _share_below(getattr(cd, attr), float(t), comparison)
                if v is not None:
                    values[name] = v
            mean = float(np.mean(list(values.values()))) if values else None
            out[metric][key] = {"mean": mean, "per_class": values}
    out["counts"] = {
        "classes": len(per_class),
        "proposals": int(sum(len(cd.p2e) for cd in per_class.values())),
        "instances": int(sum(len(cd.e2p) for cd in per_class.values())),
        "skipped_proposals": int(sum(cd.skipped_proposals for cd in per_class.values())),
        "skipped_labels": int(sum(cd.skipped_labels for cd in per_class.values())),
        "per_class": {
            name: {
                "proposals": len(cd.p2e),
                "instances": len(cd.e2p),
                "skipped_proposals": cd.skipped_proposals,
                "skipped_labels": cd.skipped_labels,
            }
            for name, cd in per_class.items()
        },
    }
    return out
