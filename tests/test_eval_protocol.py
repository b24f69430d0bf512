"""Scoring protocols (``authors`` | ``tagmap``): each difference on a constructed case with the
answer known by hand, and both protocols on the real ScanNet scene0000_00 geometry."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pyarrow as pa
import pytest

from tagmap.errors import InputError
from tagmap.evaluation.assignment import assign_proposals
from tagmap.evaluation.grid_graph import (
    GridGraph,
    SceneGeometry,
    build_grid_graph,
    grid_points,
    inside_scene,
    inside_scene_fraction,
    lattice_points,
)
from tagmap.evaluation.metrics import class_distances, distances_to_set, precision_recall
from tagmap.evaluation.protocol import AUTHORS, TAGMAP, ablation_variants, get_protocol, parse_option


def inward_box(lo, hi) -> o3d.geometry.TriangleMesh:
    """A closed box whose triangles face its inside (a room)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    m.translate(lo)
    m.triangles = o3d.utility.Vector3iVector(np.asarray(m.triangles)[:, ::-1].copy())
    return m


def solid_box(lo, hi) -> o3d.geometry.TriangleMesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    m.translate(lo)
    return m


def free_grid(lo=(0, 0, 0), hi=(4, 4, 2), spacing=0.5, geometry=None, tolerance=0.02) -> GridGraph:
    nodes, _ = grid_points(np.array(lo, float), np.array(hi, float), spacing)
    return GridGraph(nodes, None, spacing, geometry, tolerance)


def wall_geometry() -> SceneGeometry:
    """A wall 0.1 m thick at x in [1.95, 2.05], spanning y [0, 4], z [0, 2]."""
    return SceneGeometry.from_mesh(solid_box([1.95, 0, 0], [2.05, 4, 2]), samples_per_m2=50, min_samples=1000)


# --- presets and options ---------------------------------------------------------------------------


def test_presets_hold_the_authors_lattice_config_and_our_earlier_constants():
    assert (
        AUTHORS.connectivity,
        AUTHORS.edge_length,
        AUTHORS.inside_k,
        AUTHORS.inside_min_fraction,
        AUTHORS.inside_max_mean_distance_m,
        AUTHORS.lattice_outer_pad_m,
    ) == (6, "hops", 10, 0.0, 2.0, 0.1)
    assert AUTHORS.proposal_fallback == "voxel" and AUTHORS.proposal_min_extent_factor == pytest.approx(2.828)
    assert (AUTHORS.unreachable_nodes, AUTHORS.class_without_proposals, AUTHORS.threshold_comparison) == (
        "ignore",
        "drop",
        "<",
    )
    assert (
        TAGMAP.connectivity,
        TAGMAP.edge_length,
        TAGMAP.inside_k,
        TAGMAP.inside_rule,
        TAGMAP.proposal_fallback,
        TAGMAP.class_without_proposals,
    ) == (26, "euclidean", 16, "mean_dot", "pad", "recall_zero")
    assert get_protocol().name == "authors"
    p = get_protocol("authors", dict([parse_option("connectivity=26"), parse_option("threshold_comparison=<=")]))
    assert p.name == "authors+connectivity=26,threshold_comparison=<=" and p.overrides() == {
        "connectivity": 26,
        "threshold_comparison": "<=",
    }
    assert p.to_dict()["constants"]["inside_k"] == 10 and p.base == "authors"
    assert parse_option("largest_component=true") == ("largest_component", True)
    assert parse_option("proposal_pad_m=none") == ("proposal_pad_m", None)
    for bad in ("connectivity=8", "nonsense=1", "inside_k=ten", "connectivity"):
        with pytest.raises(InputError):
            get_protocol("authors", dict([parse_option(bad)]))
    with pytest.raises(InputError, match="choose one of"):
        get_protocol("paper")
    # the ablation changes one difference at a time and skips what both presets share
    variants = ablation_variants(AUTHORS, TAGMAP)
    assert variants[0][1] is AUTHORS
    assert all(len(v.overrides()) == 1 for _, v in variants[1:])
    assert "inside_max_mean_distance_m" not in {k for _, v in variants[1:] for k in v.overrides()}


# --- lattice: origin, 6 / 26 neighbours, hop count / Euclidean -------------------------------------


def test_authors_lattice_is_anchored_at_the_minimum_minus_the_pad():
    pts, shape = lattice_points(np.zeros(3), np.array([1.0, 1.25, 0.0]), 0.5, outer_pad=0.1)
    # x: [-0.1, 1.1] -> ceil(1.2 / 0.5) = 3 points, the last stops short of 1.1
    assert shape == (3, 3, 1)
    np.testing.assert_allclose(np.unique(pts[:, 0]), [-0.1, 0.4, 0.9])
    np.testing.assert_allclose(np.unique(pts[:, 1]), [-0.1, 0.4, 0.9])  # ceil(1.45 / 0.5) = 3
    np.testing.assert_allclose(np.unique(pts[:, 2]), [-0.1])


def tiny_room() -> SceneGeometry:
    """A closed 1.5 x 1.5 x 0.3 m room: the centred 0.5 m lattice has 4 inside nodes, a 2 x 2
    square at x, y in {0.5, 1.0}, z = 0.15."""
    return SceneGeometry.from_mesh(inward_box([0, 0, 0], [1.5, 1.5, 0.3]), samples_per_m2=2000)


@pytest.mark.parametrize(
    "connectivity, edge_length, diagonal_m, edges",
    [
        (26, "euclidean", np.sqrt(0.5), 6),  # 4 sides + 2 diagonals, a diagonal is 0.707 m long
        (26, "hops", 0.5, 6),  # the diagonal is one hop: 0.5 m
        (6, "hops", 1.0, 4),  # two hops round the corner
        (6, "euclidean", 1.0, 4),
    ],
)
def test_hop_count_and_euclidean_lengths_differ_on_a_diagonal(connectivity, edge_length, diagonal_m, edges):
    g = build_grid_graph(tiny_room(), spacing=0.5, connectivity=connectivity, edge_length=edge_length)
    np.testing.assert_allclose(np.sort(g.nodes[:, :2], axis=0)[[0, -1]], [[0.5, 0.5], [1.0, 1.0]])
    assert len(g) == 4 and g.n_edges == edges
    a = int(np.argmin(np.linalg.norm(g.nodes[:, :2] - [0.5, 0.5], axis=1)))
    d = int(np.argmin(np.linalg.norm(g.nodes[:, :2] - [1.0, 1.0], axis=1)))
    assert distances_to_set(g, np.array([d]))[a] == pytest.approx(diagonal_m)
    # a proposal on one corner node, the instance on the opposite one: P2E = the diagonal's length
    cd = class_distances(g, "chair", [np.array([a])], [np.array([d])])
    pr = precision_recall({"chair": cd}, [0.6, 0.8, 1.0])
    assert pr["precision"]["0.6"]["mean"] == (1.0 if diagonal_m < 0.6 else 0.0)
    assert pr["precision"]["0.8"]["mean"] == (1.0 if diagonal_m < 0.8 else 0.0)
    if edge_length == "hops":  # exact multiples of the spacing: two hops are 1.0 m, not under 1.0 m, but <=
        assert pr["precision"]["1.0"]["mean"] == (1.0 if diagonal_m < 1.0 else 0.0)
        assert precision_recall({"chair": cd}, [1.0], comparison="<=")["precision"]["1.0"]["mean"] == 1.0
    # (Euclidean lengths come from coordinates, 0.5 m up to rounding: a tie at 1.0 m falls either way)


def test_authors_graph_weights_are_exact_hops():
    room = SceneGeometry.from_mesh(inward_box([0, 0, 0], [1.5, 1.5, 0.6]), samples_per_m2=2000)
    g = build_grid_graph(
        room,
        spacing=0.5,
        connectivity=6,
        edge_length="hops",
        lattice_origin="min_corner",
        inside_rule="fraction",
        k=10,
        largest_component=False,
        line_end_tolerance_m=0.0,
    )
    # lattice x, y in {-0.1, 0.4, 0.9, 1.4}, z in {-0.1, 0.4}: the 3 x 3 x 1 points inside the room
    assert len(g) == 9 and g.n_edges == 12
    np.testing.assert_allclose(np.unique(g.nodes[:, 0]), [0.4, 0.9, 1.4])
    np.testing.assert_allclose(np.unique(g.nodes[:, 2]), [0.4])
    assert np.all(g.adjacency.data == 0.5)  # exactly, not 0.49999...
    corner = int(np.argmin(np.linalg.norm(g.nodes - [0.4, 0.4, 0.4], axis=1)))
    far = int(np.argmin(np.linalg.norm(g.nodes - [1.4, 1.4, 0.4], axis=1)))
    assert distances_to_set(g, np.array([corner]))[far] == 2.0  # four hops


# --- inside test -----------------------------------------------------------------------------------


def test_fraction_rule_by_hand_on_explicit_vertices():
    """Ten vertices on the plane z = 0, one with its normal up, nine with it down."""
    xy = np.array([[0.1 * i, 0.0] for i in range(10)])
    verts = np.c_[xy, np.zeros(10)]
    normals = np.tile([0.0, 0.0, -1.0], (10, 1))
    normals[0] = [0.0, 0.0, 1.0]
    tris = np.array([[0, 1, 2]])
    geom = SceneGeometry(verts, normals, verts, tris)
    p = np.array([[0.45, 0.0, 0.5]])  # above the plane: one dot of +0.5, nine of -0.5
    assert inside_scene_fraction(p, geom, k=10, min_fraction=0.0).tolist() == [True]  # 1 of 10 > 0 %
    assert inside_scene_fraction(p, geom, k=10, min_fraction=0.1).tolist() == [False]  # 10 % is not > 10 %
    assert inside_scene(p, geom, k=10).tolist() == [False]  # mean dot -0.4
    # the authors' function defaults (k = 5, > 20 %) are not their config: here 1 of 5 nearest is 20 %
    q = np.array([[0.0, 0.0, 0.5]])  # nearest five: vertices 0..4
    assert inside_scene_fraction(q, geom, k=5, min_fraction=0.2).tolist() == [False]
    assert inside_scene_fraction(q, geom, k=5, min_fraction=0.0).tolist() == [True]


def test_max_mean_distance_is_inclusive():
    """Six vertices at exactly 2 m from the origin, normals facing it."""
    verts = np.array([[2.0, 0, 0], [-2, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 2], [0, 0, -2]])
    geom = SceneGeometry(verts, -verts / 2.0, verts, np.array([[0, 1, 2]]))
    assert inside_scene_fraction(np.zeros((1, 3)), geom, k=6, max_mean_distance_m=2.0).tolist() == [True]
    assert inside_scene_fraction(np.zeros((1, 3)), geom, k=6, max_mean_distance_m=1.999).tolist() == [False]


def test_inside_rules_on_a_constructed_mesh():
    """A room with a solid cabinet standing in it (triangle normals face free space)."""
    mesh = inward_box([0, 0, 0], [4, 4, 2.5]) + solid_box([1, 1, 0], [2, 2, 1])
    geom = SceneGeometry.from_mesh(mesh, samples_per_m2=400)
    pts = np.array(
        [
            [3.0, 3.0, 1.2],  # in the room
            [1.5, 1.5, 0.8],  # inside the cabinet, under its top: every nearby normal faces away
            [5.0, 2.0, 1.2],  # behind the room's wall (its normals face the room)
            [3.0, 3.0, 0.0005],  # 0.5 mm above the floor
            [3.0, 3.0, 0.0],  # on the floor
            [30.0, 30.0, 30.0],
        ]
    )  # far away
    assert inside_scene_fraction(pts, geom, k=10).tolist() == [True, False, False, True, True, False]
    # the mean-dot rule needs more than 1 mm of free space in front of the surface
    assert inside_scene(pts, geom, k=16).tolist() == [True, False, False, False, False, False]


# --- proposal node assignment --------------------------------------------------------------------


def test_voxel_fallback_takes_only_nodes_whose_voxel_the_box_touches():
    g = free_grid()
    small = [1.1, 1.1, 1.1, 1.2, 1.2, 1.2]  # no node inside
    # enlarged to 1.414 m about (1.15, 1.15, 1.15): candidates {0.5, 1.0, 1.5}^3; the nearest box
    # point is 0.1 m from 1.0 on each axis (in its voxel), 0.6 m from 0.5 and 0.3 m from 1.5 (not)
    (nodes,) = assign_proposals(g, [small], fallback="voxel")
    np.testing.assert_allclose(g.nodes[nodes], [[1.0, 1.0, 1.0]])
    (padded,) = assign_proposals(g, [small], fallback="pad")
    assert len(padded) == 8  # {1.0, 1.5}^3 within the 0.5 m pad
    # an axis already longer than 1.414 m is not enlarged: x = 0.5 is 0.1 m from the box (in its
    # voxel) but outside the candidate box, which keeps x in [0.6, 2.4]
    long_x = [0.6, 1.1, 1.1, 2.4, 1.2, 1.2]
    (nodes,) = assign_proposals(g, [long_x], fallback="voxel")
    np.testing.assert_allclose(g.nodes[nodes], [[1.0, 1.0, 1.0], [1.5, 1.0, 1.0], [2.0, 1.0, 1.0]])
    (padded,) = assign_proposals(g, [long_x], fallback="pad")
    assert len(padded) == 5 * 2 * 2  # x in {0.5 .. 2.5}, y, z in {1.0, 1.5}
    # a box with nodes inside keeps exactly those under both rules
    big = [0.9, 0.9, 0.9, 1.6, 1.1, 1.1]
    for fallback in ("voxel", "pad"):
        (nodes,) = assign_proposals(g, [big], fallback=fallback)
        np.testing.assert_allclose(g.nodes[nodes], [[1.0, 1.0, 1.0], [1.5, 1.0, 1.0]])


def test_voxel_fallback_needs_a_free_line():
    g = free_grid(geometry=wall_geometry(), tolerance=0.0)
    box = [2.1, 1.1, 1.1, 2.2, 1.2, 1.2]  # just right of the wall, no node inside
    # x = 2.0 (0.1 m away, in its voxel) lies inside the wall: its line to the box leaves the wall
    # through a face and is blocked; x = 2.5 is 0.3 m away (outside its voxel): no node at all
    (nodes,) = assign_proposals(g, [box], fallback="voxel")
    assert len(nodes) == 0
    (padded,) = assign_proposals(g, [box], fallback="pad", delta=0.7)
    assert set(np.round(g.nodes[padded][:, 0], 6).tolist()) == {2.5}


# --- P2E / E2P rules -----------------------------------------------------------------------------


def corridor_with_island() -> GridGraph:
    """Nodes 0..4 on a chain at 0.5 m, node 5 with no edge."""
    nodes = np.vstack([np.c_[np.arange(5) * 0.5, np.zeros(5), np.zeros(5)], [[10.0, 0, 0]]])
    return GridGraph.from_edges(nodes, np.stack([np.arange(4), np.arange(1, 5)], 1), 0.5, spacing=0.5)


def test_unreachable_nodes_miss_or_are_left_out():
    g = corridor_with_island()
    props, inst = [np.array([0, 5]), np.array([5])], [np.array([2])]
    miss = class_distances(g, "bed", props, inst, unreachable="miss")
    ignore = class_distances(g, "bed", props, inst, unreachable="ignore")
    assert np.isinf(miss.p2e).all()
    assert ignore.p2e[0] == pytest.approx(1.0) and np.isinf(ignore.p2e[1])  # all unreachable: still inf
    # E2P of an instance with one unreachable node
    e_miss = class_distances(g, "bed", [np.array([0])], [np.array([1, 5])], unreachable="miss")
    e_ignore = class_distances(g, "bed", [np.array([0])], [np.array([1, 5])], unreachable="ignore")
    assert np.isinf(e_miss.e2p[0]) and e_ignore.e2p[0] == pytest.approx(0.5)


def test_class_without_proposals_under_both_protocols():
    g = corridor_with_island()
    sink = class_distances(g, "sink", [np.array([1])], [np.array([1])])
    for rule, expected_recall in (("recall_zero", {"sink": 1.0, "toilet": 0.0}), ("drop", {"sink": 1.0})):
        toilet = class_distances(g, "toilet", [], [np.array([3]), np.array([4])], no_proposals=rule)
        # proposals that exist but have no node count as none
        toilet_nodeless = class_distances(g, "toilet", [np.zeros(0, np.int64)], [np.array([3])], no_proposals=rule)
        for cd in (toilet, toilet_nodeless):
            pr = precision_recall({"sink": sink, "toilet": cd}, [0.5])
            assert pr["precision"]["0.5"]["per_class"] == {"sink": 1.0}  # no precision entry either way
            assert pr["recall"]["0.5"]["per_class"] == expected_recall
            assert pr["recall"]["0.5"]["mean"] == (0.5 if rule == "recall_zero" else 1.0)
    assert np.isnan(class_distances(g, "toilet", [], [np.array([3])], no_proposals="drop").e2p).all()


def test_class_without_labelled_nodes_skips_or_misses_its_proposals():
    g = corridor_with_island()
    miss = class_distances(g, "lamp", [np.array([1])], [np.zeros(0, np.int64)], no_gt_nodes="miss")
    skip = class_distances(g, "lamp", [np.array([1])], [np.zeros(0, np.int64)], no_gt_nodes="skip")
    assert np.isinf(miss.p2e[0]) and np.isnan(skip.p2e[0])
    assert precision_recall({"lamp": skip}, [2.0])["precision"]["2.0"]["mean"] is None
    assert precision_recall({"lamp": miss}, [2.0])["precision"]["2.0"]["mean"] == 0.0


# --- the real ScanNet scene0000_00 geometry ------------------------------------------------------


@pytest.fixture(scope="module")
def scannet_gt(shared_data):
    from tagmap.evaluation.ground_truth import load_ground_truth

    return load_ground_truth(shared_data / "scannet_scene0000_00_mmdet3d" / "instance_data" / "scene0000_00")


def gt_boxes_as_proposals(gt) -> pa.Table:
    labels = gt.of_kind("objects")
    boxes = np.array([lab.box for lab in labels])
    cols = {
        "tag": pa.array([lab.class_name for lab in labels]),
        "proposal_id": pa.array([f"{lab.class_name}#{i}" for i, lab in enumerate(labels)]),
    }
    for j, c in enumerate(("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")):
        cols[c] = pa.array(boxes[:, j])
    return pa.table(cols)


def test_scannet_grid_graphs_follow_their_protocols(scannet_gt):
    from scipy.sparse.csgraph import connected_components

    from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for

    ga, gt_ = grid_graph_for(scannet_gt, AUTHORS), grid_graph_for(scannet_gt, TAGMAP)
    lo = scannet_gt.geometry.bounds[0]
    rel = (ga.nodes - (lo - 0.1)) / 0.5
    np.testing.assert_allclose(rel, np.round(rel), atol=1e-6)  # anchored lattice
    assert 700 < len(ga) < 1400 and 700 < len(gt_) < 1400  # a 7 x 7 x 3 m room at 0.5 m
    coo = ga.adjacency.tocoo()
    steps = np.abs(ga.nodes[coo.row] - ga.nodes[coo.col])
    assert np.all(coo.data == 0.5) and np.all((steps > 0.25).sum(axis=1) == 1)  # axis neighbours only
    d = distances_to_set(ga, np.array([0]))
    finite = d[np.isfinite(d)]
    np.testing.assert_array_equal(finite * 2, np.round(finite * 2))  # multiples of 0.5 m
    # the authors keep sealed-off nodes (they are left out of the means); tagmap prunes them
    assert connected_components(ga.adjacency, directed=False)[0] > 1
    assert connected_components(gt_.adjacency, directed=False)[0] == 1
    assert (np.abs(gt_.nodes[gt_.adjacency.tocoo().row] - gt_.nodes[gt_.adjacency.tocoo().col]) > 0.25).sum(
        1
    ).max() == 3
    # the ground-truth boxes as proposals: every proposal node is a labelled node of its class
    # (inside the box, or within 1 m with a free line), so P2E = 0 under both protocols
    proposals = gt_boxes_as_proposals(scannet_gt)
    with pytest.raises(ValueError, match="other grid constants"):
        evaluate_scene(scannet_gt, proposals, "objects", graph=gt_, protocol=AUTHORS)
    for protocol, graph in ((AUTHORS, ga), (TAGMAP, gt_)):
        ev = evaluate_scene(scannet_gt, proposals, "objects", graph=graph, protocol=protocol)
        p2e = np.concatenate([cd.p2e for cd in ev.per_class.values()])
        assert np.all(p2e[~np.isnan(p2e)] == 0.0) and np.isnan(p2e).sum() <= 2
        pr = precision_recall(ev.per_class, [0.1, 2.0])
        assert pr["precision"]["0.1"]["mean"] == 1.0
        assert pr["recall"]["2.0"]["mean"] >= 0.9
        assert len(pr["recall"]["2.0"]["per_class"]) == 13
