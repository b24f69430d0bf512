"""Metric functions of tagmap.evaluation on hand-built graphs and geometry with known answers."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from tagmap.evaluation.grid_graph import GridGraph, SceneGeometry, build_grid_graph, grid_points, inside_scene
from tagmap.evaluation.metrics import (
    ClassDistances,
    class_distances,
    distances_to_set,
    pool,
    precision_recall,
)


def corridor(n: int = 11, spacing: float = 0.5) -> GridGraph:
    """Nodes on the x axis 0, 0.5, ..., joined in a chain."""
    nodes = np.stack([np.arange(n) * spacing, np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return GridGraph.from_edges(nodes, edges, spacing=spacing)


def box_mesh(box, inward: bool = False) -> o3d.geometry.TriangleMesh:
    lo, hi = np.asarray(box[:3], float), np.asarray(box[3:], float)
    m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    m.translate(lo)
    if inward:
        tri = np.asarray(m.triangles)
        m.triangles = o3d.utility.Vector3iVector(tri[:, ::-1].copy())
    return m


def room_with_wall(gap_at_y: bool = True) -> SceneGeometry:
    """A closed 4 x 4 x 2.5 m room (faces inward) split at x = 2 by a wall 0.2 m thick that leaves
    a 1 m gap at y in [3, 4] (or no gap)."""
    room = box_mesh([0, 0, 0, 4, 4, 2.5], inward=True)
    wall = box_mesh([1.9, 0, 0, 2.1, 3.0 if gap_at_y else 4.0, 2.5])
    return SceneGeometry.from_mesh(room + wall, samples_per_m2=300)


def test_corridor_distances_and_p2e_e2p():
    g = corridor()
    d = distances_to_set(g, np.array([10]))
    np.testing.assert_allclose(d, 5.0 - np.arange(11) * 0.5)
    cd = class_distances(
        g, "fridge", proposal_nodes=[np.array([0, 1]), np.array([9, 10])], instance_nodes=[np.array([10])]
    )
    np.testing.assert_allclose(cd.p2e, [4.75, 0.25])
    np.testing.assert_allclose(cd.e2p, [0.0])  # the instance's node is a proposal node
    cd2 = class_distances(g, "fridge", [np.array([0, 1])], [np.array([10]), np.array([4])])
    np.testing.assert_allclose(cd2.e2p, [4.5, 1.5])


def test_multi_source_takes_the_nearest_target():
    g = corridor()
    d = distances_to_set(g, np.array([0, 10]))
    np.testing.assert_allclose(d, np.minimum(np.arange(11) * 0.5, 5.0 - np.arange(11) * 0.5))


def test_unreachable_node_is_inf_and_misses_every_threshold():
    g = corridor(5)
    nodes = np.vstack([g.nodes, [[10.0, 0, 0]]])  # node 5 has no edge
    g2 = GridGraph.from_edges(nodes, np.stack([np.arange(4), np.arange(1, 5)], 1))
    d = distances_to_set(g2, np.array([0]))
    assert np.isinf(d[5]) and d[4] == pytest.approx(2.0)
    cd = class_distances(g2, "bed", [np.array([5]), np.array([1])], [np.array([0])])
    assert np.isinf(cd.p2e[0]) and cd.p2e[1] == pytest.approx(0.5)
    pr = precision_recall({"bed": cd}, [1.0, 100.0])
    assert pr["precision"]["100.0"]["per_class"]["bed"] == 0.5  # inf never counts
    assert pr["counts"]["skipped_proposals"] == 0


def test_skipped_and_missing_classes():
    g = corridor()
    # one proposal with no nodes (skipped), one label with no nodes (skipped)
    cd = class_distances(g, "sink", [np.array([], np.int64), np.array([2])], [np.array([2]), np.array([], np.int64)])
    assert cd.skipped_proposals == 1 and cd.skipped_labels == 1
    # a class with instances and no proposals: recall 0, no precision entry
    none = class_distances(g, "toilet", [], [np.array([3])])
    pr = precision_recall({"sink": cd, "toilet": none}, [0.5])
    assert pr["precision"]["0.5"]["per_class"] == {"sink": 1.0}
    assert pr["recall"]["0.5"]["per_class"] == {"sink": 1.0, "toilet": 0.0}
    assert pr["recall"]["0.5"]["mean"] == 0.5
    assert pr["counts"]["skipped_proposals"] == 1 and pr["counts"]["skipped_labels"] == 1


def test_thresholds_are_strict_and_pooling_is_per_class():
    a = {"bed": ClassDistances("bed", np.array([0.5, 2.0]), np.array([0.2]))}
    b = {
        "bed": ClassDistances("bed", np.array([0.1]), np.array([3.0])),
        "sofa": ClassDistances("sofa", np.array([0.0]), np.array([0.0])),
    }
    pooled = pool([a, b])
    pr = precision_recall(pooled, [0.5, 1.0])
    assert pr["precision"]["0.5"]["per_class"]["bed"] == pytest.approx(1 / 3)  # 0.5 is not < 0.5
    assert pr["precision"]["1.0"]["per_class"]["bed"] == pytest.approx(2 / 3)
    assert pr["recall"]["1.0"]["per_class"]["bed"] == pytest.approx(0.5)
    assert pr["precision"]["1.0"]["mean"] == pytest.approx((2 / 3 + 1.0) / 2)  # mean over classes, not proposals


def test_grid_points_cover_bounds_centred():
    pts, shape = grid_points(np.zeros(3), np.array([1.2, 1.0, 0.0]), 0.5)
    assert shape == (3, 3, 1)
    np.testing.assert_allclose(pts[:, 0].min(), 0.1)
    np.testing.assert_allclose(pts[:, 0].max(), 1.1)


def test_inside_scene_uses_distance_and_normal_side():
    geom = room_with_wall()
    pts = np.array(
        [
            [1.0, 1.0, 1.2],  # in the room
            [6.5, 2.0, 1.2],  # outside the room, next to its wall (wrong side)
            [30.0, 30.0, 30.0],  # far away
            [2.0, 1.0, 1.2],
        ]
    )  # inside the wall box (its normals point away)
    assert inside_scene(pts, geom).tolist() == [True, False, False, False]


def test_wall_blocks_the_straight_line():
    geom = room_with_wall(gap_at_y=True)
    g = build_grid_graph(geom, spacing=0.5)
    assert len(g) > 0 and np.all((g.nodes > 0) & (g.nodes < [4, 4, 2.5]))
    a = np.argmin(np.linalg.norm(g.nodes - [0.75, 0.75, 1.25], axis=1))
    b = np.argmin(np.linalg.norm(g.nodes - [3.25, 0.75, 1.25], axis=1))
    straight = np.linalg.norm(g.nodes[a] - g.nodes[b])
    d = distances_to_set(g, np.array([a]))[b]
    # the path goes round the wall's end at y = 3: at least up to y ~ 3 and back
    assert d > straight + 2 * 2.0
    assert d < straight + 2 * 3.5
    assert not g.segments_free(g.nodes[[a]], g.nodes[[b]])[0]
    # without a gap the two halves are not connected at all
    closed_geom = room_with_wall(gap_at_y=False)
    closed = build_grid_graph(closed_geom, spacing=0.5, largest_component=False)
    a2 = np.argmin(np.linalg.norm(closed.nodes - [0.75, 0.75, 1.25], axis=1))
    b2 = np.argmin(np.linalg.norm(closed.nodes - [3.25, 0.75, 1.25], axis=1))
    assert np.isinf(distances_to_set(closed, np.array([a2]))[b2])
    # by default only the largest connected part is kept (here: one half of the room)
    pruned = build_grid_graph(closed_geom, spacing=0.5)
    assert 0 < len(pruned) < len(closed)
    side = pruned.nodes[:, 0] < 2.0
    assert side.all() or (~side).all()
