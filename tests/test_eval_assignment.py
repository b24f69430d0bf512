"""Node assignment rules (paper appendix algorithms) on boxes with answers known by hand."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from tagmap.evaluation.assignment import (
    assign_labels,
    assign_object_labels,
    assign_proposals,
    assign_region_labels,
    inside_mask,
    nearest_box_points,
)
from tagmap.evaluation.grid_graph import GridGraph, SceneGeometry, grid_points


def free_grid(lo=(0, 0, 0), hi=(4, 4, 2), spacing=0.5, geometry=None) -> GridGraph:
    nodes, _ = grid_points(np.array(lo, float), np.array(hi, float), spacing)
    return GridGraph(nodes, None, spacing, geometry)


def wall_geometry() -> SceneGeometry:
    """A wall 0.1 m thick at x in [1.95, 2.05], spanning y [0, 4], z [0, 2]."""
    m = o3d.geometry.TriangleMesh.create_box(0.1, 4.0, 2.0)
    m.translate([1.95, 0.0, 0.0])
    return SceneGeometry.from_mesh(m, samples_per_m2=50, min_samples=1000)


def test_inside_mask_and_nearest_point():
    nodes = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])
    m = inside_mask(nodes, [[0, 0, 0, 1, 1, 1]])
    assert m.tolist() == [[True, True, False]]  # closed box
    np.testing.assert_allclose(nearest_box_points([[2.0, 0.5, -1.0]], np.array([[0, 0, 0, 1, 1, 1.0]])), [[1, 0.5, 0]])


def test_proposal_takes_inside_nodes_only_when_there_are_some():
    g = free_grid()
    box = [0.9, 0.9, 0.9, 1.6, 1.1, 1.1]  # holds nodes (1,1,1) and (1.5,1,1)
    (nodes,) = assign_proposals(g, [box])
    np.testing.assert_allclose(g.nodes[nodes], [[1, 1, 1], [1.5, 1, 1]])


def test_small_proposal_inflates_past_the_grid_spacing():
    g = free_grid()
    box = [1.1, 1.1, 1.1, 1.2, 1.2, 1.2]  # no node inside; inflated by 0.5 m -> [0.6, 1.7]^3
    (nodes,) = assign_proposals(g, [box])
    got = {tuple(p) for p in g.nodes[nodes]}
    assert got == {(x, y, z) for x in (1.0, 1.5) for y in (1.0, 1.5) for z in (1.0, 1.5)}


def test_inflated_proposal_needs_a_free_line():
    g = free_grid(geometry=wall_geometry())
    box = [2.1, 1.1, 1.1, 2.2, 1.2, 1.2]  # just right of the wall, no node inside
    (nodes,) = assign_proposals(g, [box], delta=0.7)  # inflated x range [1.4, 2.9]
    xs = set(np.round(g.nodes[nodes][:, 0], 6).tolist())
    assert xs == {2.5}  # nodes at x = 1.5 are behind the wall; x = 2.0 lie in the wall plane and hit it
    assert len(nodes) == 9  # y, z in {0.5, 1.0, 1.5}


def test_object_label_ring_is_one_metre_euclidean_and_visible():
    g = free_grid(hi=(6, 6, 2))
    box = np.array([[2.9, 2.9, 0.9, 3.1, 3.1, 1.1]])  # holds node (3, 3, 1)
    (nodes,) = assign_object_labels(g, box)
    pts = g.nodes[nodes]
    d = np.linalg.norm(pts - nearest_box_points(pts, np.repeat(box, len(pts), 0)), axis=1)
    assert np.all(d <= 1.0 + 1e-9)
    # every node within 1 m of the box is taken (no geometry blocks)
    all_d = np.linalg.norm(g.nodes - nearest_box_points(g.nodes, np.repeat(box, len(g.nodes), 0)), axis=1)
    assert set(nodes.tolist()) == set(np.flatnonzero(all_d <= 1.0).tolist())
    assert [3.0, 3.0, 1.0] in pts.tolist()
    # a box-corner node at L-inf distance 1 but Euclidean > 1 is not taken
    assert [2.0, 2.0, 1.0] not in pts.tolist()


def test_object_label_does_not_see_through_a_wall():
    g = free_grid(geometry=wall_geometry())
    box = np.array([[2.1, 1.9, 0.9, 2.4, 2.1, 1.1]])  # against the wall's right face
    (nodes,) = assign_object_labels(g, box)
    assert len(nodes) > 0
    assert np.all(g.nodes[nodes][:, 0] > 2.05)


def test_region_label_takes_inside_nodes_and_kinds_dispatch():
    g = free_grid()
    region = [0.0, 0.0, 0.0, 1.0, 1.0, 0.0]
    obj = [3.6, 3.6, 1.6, 3.7, 3.7, 1.7]  # no node inside: ring only
    (r,) = assign_region_labels(g, [region])
    assert len(r) == 9
    both = assign_labels(g, np.array([region, obj]), ["region", "object"])
    np.testing.assert_array_equal(both[0], r)
    assert len(both[1]) > 0 and not inside_mask(g.nodes[both[1]], [obj]).any()
    # a label far outside the grid gets no nodes (skipped)
    (far,) = assign_labels(g, np.array([[20.0, 20, 20, 21, 21, 21]]), ["object"])
    assert len(far) == 0
