"""Segment free-line tests against a wall with known answers."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from tagmap.raycast import raycasting_scene, segments_free


def wall_scene():
    m = o3d.geometry.TriangleMesh.create_box(0.1, 2.0, 2.0)  # x in [0.95, 1.05]
    m.translate([0.95, -1.0, 0.0])
    return raycasting_scene(np.asarray(m.vertices), np.asarray(m.triangles))


def test_wall_blocks_and_tolerances_forgive_the_ends():
    scene = wall_scene()
    a = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    b = np.array([[2.0, 0.0, 1.0], [0.9, 0.0, 1.0], [0.97, 0.0, 1.0], [2.0, 1.5, 1.0]])
    # through the wall; stops short; ends 2 cm inside the wall's face; crosses it obliquely
    np.testing.assert_array_equal(segments_free(scene, a, b), [False, True, False, False])
    # a hit within the end tolerance does not block; the crossing still does
    np.testing.assert_array_equal(segments_free(scene, a, b, end_tolerance_m=0.05), [False, True, True, False])
    # segments no longer than the tolerances together are free; batching changes nothing
    np.testing.assert_array_equal(
        segments_free(scene, [[0.9, 0, 1]], [[1.0, 0, 1]], start_tolerance_m=0.05, end_tolerance_m=0.05), [True]
    )
    np.testing.assert_array_equal(segments_free(scene, a, b, batch=1), segments_free(scene, a, b))
