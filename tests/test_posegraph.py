"""Pose-graph distances on hand-built graphs: a corridor, a wall (small open3d mesh) blocking a
straight line, unreachable places, boxes, and the Parquet round trip."""

from __future__ import annotations

import math

import duckdb
import numpy as np
import open3d as o3d
import pyarrow as pa
import pytest
from viewpoint_helpers import viewpoint_table

from tagmap.errors import InputError
from tagmap.mapdir import artifacts
from tagmap.posegraph import PoseGraph, build_pose_graph
from tagmap.viewpoints import ViewpointTable


def viewpoints_at(centres, kept=None) -> ViewpointTable:
    T = np.tile(np.eye(4), (len(centres), 1, 1))
    T[:, :3, 3] = centres
    return viewpoint_table(T, fx=500.0, width=640, height=480, far=3.0, depth_p80=1.0, kept=kept, image_path="")


def wall(x0=0.95, x1=1.05, y0=-1.0, y1=0.5, z0=0.0, z1=2.0) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    m.translate([x0, y0, z0])
    return m


def graph_of(centres, mesh=None, radius=1.1, kept=None) -> PoseGraph:
    nodes, edges, info = build_pose_graph(viewpoints_at(centres, kept), mesh=mesh, radius_m=radius)
    return PoseGraph.from_tables(nodes, edges, mesh=mesh)


def test_corridor_path_and_legs():
    # an L-shaped corridor of camera centres 1 m apart at height 1 m
    corridor = [(0, 0, 1), (1, 0, 1), (2, 0, 1), (2, 1, 1), (2, 2, 1)]
    g = graph_of(corridor)
    assert (g.n_nodes, g.n_edges, g.n_components) == (5, 4, 1)
    assert g.path_length((0, 0, 1), (2, 2, 1)) == pytest.approx(4.0)
    # off-graph points: legs to the nearest node, 0.5 m and 0.3 m
    p = g.path((0, -0.5, 1), (2.3, 2, 1))
    assert p.reachable and p.length_m == pytest.approx(0.5 + 4.0 + 0.3)
    assert (p.entry_leg_m, p.exit_leg_m, p.graph_m) == pytest.approx((0.5, 0.3, 4.0))
    assert p.nodes == [0, 1, 2, 3, 4]
    # the graph distance is longer than the straight line (2 sqrt 2), as a walk around the corner is
    assert g.path_length((0, 0, 1), (2, 2, 1)) > math.dist((0, 0, 1), (2, 2, 1))


def test_wall_blocks_a_straight_line_and_the_path_goes_around():
    A, B, D = (0, 0, 1), (2, 0, 1), (1, 1, 1)
    free = graph_of([A, B, D], radius=2.1)
    assert free.path_length(A, B) == pytest.approx(2.0)  # direct edge
    nodes, edges, info = build_pose_graph(viewpoints_at([A, B, D]), mesh=wall(), radius_m=2.1)
    assert info["n_blocked_pairs"] == 1 and info["n_edges"] == 2 and info["n_components"] == 1
    pairs = set(zip(edges.column("src").to_pylist(), edges.column("dst").to_pylist()))
    assert (0, 1) not in pairs
    g = PoseGraph.from_tables(nodes, edges, mesh=wall())
    # around the wall's end through D: 2 * sqrt(2)
    assert g.path_length(A, B) == pytest.approx(2 * math.sqrt(2))
    # legacy and tensor meshes both work
    g_t = PoseGraph.from_tables(nodes, edges, mesh=o3d.t.geometry.TriangleMesh.from_legacy(wall()))
    assert g_t.path_length(A, B) == pytest.approx(2 * math.sqrt(2))


def test_leg_skips_the_nearest_node_behind_a_wall():
    F, A, B, D = (0.7, 0, 1), (0, 0, 1), (2, 0, 1), (1, 1, 1)
    g = graph_of([F, A, B, D], mesh=wall(), radius=2.1)
    q = (1.2, 0, 1)  # F is nearest (0.5 m) but behind the wall; B (0.8 m) is the entry
    node, leg = g.entry(q)
    assert node == 2 and leg == pytest.approx(0.8)
    no_mesh = graph_of([F, A, B, D], radius=2.1)
    assert no_mesh.entry(q) == (0, pytest.approx(0.5))


def test_unreachable_places():
    g = graph_of([(0, 0, 1), (1, 0, 1), (10, 0, 1), (11, 0, 1)])
    assert g.n_components == 2 and g.info()["component_sizes"] == [2, 2]
    p = g.path((0, 0, 1), (11, 0, 1))
    assert not p.reachable and math.isinf(p.length_m) and "unconnected" in p.reason
    assert p.to_dict()["length_m"] is None
    # a point walled in on every side sees no node
    box = o3d.geometry.TriangleMesh.create_box(2, 2, 2)
    box.translate([4, -1, 0])
    g2 = graph_of([(0, 0, 1), (1, 0, 1)], mesh=box)
    p2 = g2.path((5, 0, 1), (0, 0, 1))
    assert not p2.reachable and "free line" in p2.reason


def test_box_aware_legs():
    g = graph_of([(0, 0, 1), (1, 0, 1), (2, 0, 1)])
    # a box holding node 0 enters there with a zero leg
    assert g.entry([-0.5, -0.5, 0.5, 0.5, 0.5, 1.5]) == (0, 0.0)
    # a box beside the corridor: leg = distance from node 2 to the box face (0.4 m)
    box = [2.4, -0.2, 0.0, 3.0, 0.2, 2.0]
    assert g.box_box_length([-0.5, -0.5, 0.5, 0.5, 0.5, 1.5], box) == pytest.approx(2.0 + 0.4)
    assert g.point_box_length((0, 0.3, 1), box) == pytest.approx(0.3 + 2.0 + 0.4)
    with pytest.raises(ValueError):
        g.entry([1, 2])


def test_overlapping_places_are_zero_apart():
    g = graph_of([(0, 0, 1), (1, 0, 1), (2, 0, 1)])
    # two long boxes that overlap around x = 1, each nearest to a different end node
    a, b = [-0.5, -0.2, 0.5, 1.2, 0.2, 1.5], [0.8, -0.2, 0.5, 2.5, 0.2, 1.5]
    p = g.path(a, b)
    assert p.reachable and p.length_m == 0.0 and p.reason == "the places overlap"
    assert g.point_box_length((1.0, 0.0, 1.0), b) == 0.0
    # touching is overlapping; a 1 cm gap is not
    assert g.box_box_length(a, [1.2, -0.2, 0.5, 2.5, 0.2, 1.5]) == 0.0
    assert g.box_box_length(a, [1.21, -0.2, 0.5, 2.5, 0.2, 1.5]) > 0.0


def test_kept_viewpoints_only_and_weights_from_tables():
    g = graph_of([(0, 0, 1), (1, 0, 1), (2, 0, 1)], kept=np.array([True, False, True]), radius=1.1)
    assert g.n_nodes == 2 and g.n_edges == 0 and g.viewpoint_ids == ["v0", "v2"]
    # hand-built tables with non-contiguous ids: the long edge loses to two short ones
    nodes = pa.table(
        {
            "node_id": pa.array([10, 20, 30], pa.int32()),
            "viewpoint_id": ["a", "b", "c"],
            "x": [0.0, 1.0, 2.0],
            "y": [0.0, 0.5, 0.0],
            "z": [0.0, 0.0, 0.0],
        }
    )
    edges = pa.table(
        {
            "src": pa.array([10, 10, 20], pa.int32()),
            "dst": pa.array([30, 20, 30], pa.int32()),
            "length_m": [5.0, 1.0, 1.0],
        }
    )
    g2 = PoseGraph.from_tables(nodes, edges)
    p = g2.path((0, 0, 0), (2, 0, 0))
    assert p.length_m == pytest.approx(2.0) and p.nodes == [10, 20, 30]
    bad = pa.table({"src": pa.array([10], pa.int32()), "dst": pa.array([99], pa.int32()), "length_m": [1.0]})
    with pytest.raises(InputError, match="99"):
        PoseGraph.from_tables(nodes, bad)


def test_round_trip_through_map_directory_with_mesh(tmp_path):
    F, A, B, D = (0.7, 0, 1), (0, 0, 1), (2, 0, 1), (1, 1, 1)
    nodes, edges, info = build_pose_graph(viewpoints_at([F, A, B, D]), mesh=wall(), radius_m=2.1)
    assert PoseGraph.load(tmp_path) is None
    artifacts.write_pose_graph(tmp_path, nodes, edges)
    o3d.io.write_triangle_mesh(str(tmp_path / "mesh.ply"), wall())
    g = PoseGraph.load(tmp_path)
    assert g.has_mesh
    assert g.path_length(A, B) == pytest.approx(2 * math.sqrt(2))
    # the loaded mesh matters for legs: from (1.2, 0, 1) node F (0.5 m) is behind the wall
    assert g.entry((1.2, 0, 1))[0] == 2
    rows = duckdb.sql(
        f"SELECT src, dst, length_m FROM '{tmp_path / 'pose_graph_edges.parquet'}' ORDER BY src, dst"
    ).fetchall()
    # F-A, F-D, A-D, D-B; F-B and A-B cross the wall
    assert [(r[0], r[1]) for r in rows] == [(0, 1), (0, 3), (1, 3), (2, 3)]
    assert rows[2][2] == pytest.approx(math.sqrt(2))
    n_df = duckdb.sql(f"SELECT node_id, viewpoint_id, x FROM '{tmp_path / 'pose_graph_nodes.parquet'}'").df()
    assert list(n_df["viewpoint_id"]) == ["v0", "v1", "v2", "v3"]


def test_a_mesh_file_is_read_on_the_first_free_line_test(tmp_path):
    """PoseGraph.load (and so TagMapTools.open) leaves mesh.ply unread until a path needs it;
    then the wall blocks as it does for a mesh given as an object."""
    from tagmap.mapdir import artifacts

    A, B, D = (0, 0, 1), (2, 0, 1), (1, 1, 1)
    nodes, edges, _ = build_pose_graph(viewpoints_at([A, B, D]), mesh=wall(), radius_m=2.1)
    artifacts.write_pose_graph(tmp_path, nodes, edges)
    o3d.io.write_triangle_mesh(str(tmp_path / artifacts.MESH_FILE), wall())
    g = PoseGraph.load(tmp_path)
    assert g.tester._loaded is False
    row, leg = g.entry([2.0, 0.5, 1.0])  # B is nearest; the wall (x 0.95-1.05) does not stand between
    assert g.tester._loaded is True and g.has_mesh and row == 1
    assert g.path_length(A, B) == pytest.approx(2 * math.sqrt(2))
