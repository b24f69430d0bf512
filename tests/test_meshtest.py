"""Free-line tests in numpy (``tagmap.meshtest``): the wall's known answers, PLY files as open3d
writes them (binary and ASCII) and broken ones refused in one line, the same answers as open3d's
ray casts on a real TSDF mesh of 7-Scenes, and the grid cache of a published mesh."""

from __future__ import annotations

import json
import os

import numpy as np
import open3d as o3d
import pytest

from tagmap.errors import InputError
from tagmap.meshtest import TriangleGrid, read_ply
from tagmap.raycast import raycasting_scene, segments_free


def wall():
    m = o3d.geometry.TriangleMesh.create_box(0.1, 2.0, 2.0)  # x in [0.95, 1.05]
    m.translate([0.95, -1.0, 0.0])
    return m


A = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
B = np.array([[2.0, 0.0, 1.0], [0.9, 0.0, 1.0], [0.97, 0.0, 1.0], [2.0, 1.5, 1.0]])


def test_wall_blocks_and_tolerances_forgive_the_ends():
    m = wall()
    g = TriangleGrid(np.asarray(m.vertices), np.asarray(m.triangles))
    # through the wall; stops short; ends 2 cm inside the wall's face; crosses it obliquely
    np.testing.assert_array_equal(g.segments_free(A, B), [False, True, False, False])
    np.testing.assert_array_equal(g.segments_free(A, B, end_tolerance_m=0.05), [False, True, True, False])
    np.testing.assert_array_equal(g.segments_free([[0.9, 0, 1]], [[1.0, 0, 1]], 0.05, 0.05), [True])
    # a coarse grid (one cell) gives the same answers
    np.testing.assert_array_equal(
        TriangleGrid(np.asarray(m.vertices), np.asarray(m.triangles), cell_m=10.0).segments_free(A, B),
        g.segments_free(A, B),
    )
    assert TriangleGrid(np.zeros((0, 3)), np.zeros((0, 3), int)).segments_free(A, B).all()


@pytest.mark.parametrize("ascii_ply", [False, True])
def test_ply_files_as_open3d_writes_them(tmp_path, ascii_ply):
    m = wall()
    p = tmp_path / "mesh.ply"
    o3d.io.write_triangle_mesh(str(p), m, write_ascii=ascii_ply)
    v, t = read_ply(p)
    np.testing.assert_allclose(v, np.asarray(m.vertices), atol=1e-6)
    np.testing.assert_array_equal(t, np.asarray(m.triangles))


def test_broken_ply_files_are_refused_in_one_line(tmp_path):
    m = wall()
    p = tmp_path / "mesh.ply"
    o3d.io.write_triangle_mesh(str(p), m)
    data = p.read_bytes()
    (tmp_path / "short.ply").write_bytes(data[:-20])
    (tmp_path / "text.ply").write_text("solid cube\n")
    quads = b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    quads += (
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"
    )
    (tmp_path / "quads.ply").write_bytes(quads)
    for name, words in (("short.ply", "truncated"), ("text.ply", "not a PLY file"), ("quads.ply", "not triangles")):
        with pytest.raises(InputError, match=words) as e:
            read_ply(tmp_path / name)
        assert name in str(e.value) and "\n" not in str(e.value)


def test_same_answers_as_open3d_on_a_real_tsdf_mesh(sevenscenes):
    from tagmap.ingest import ingest_scene
    from tagmap.mesh import build_mesh

    frames = ingest_scene(sevenscenes, stride=40, progress=False)  # 5 frames, GT poses + depth
    mesh = build_mesh(frames, voxel_size_m=0.04, progress=False)
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    assert len(t) > 5000
    rng = np.random.default_rng(0)
    lo, hi = v.min(axis=0), v.max(axis=0)
    a = rng.uniform(lo, hi, (600, 3))
    b = a + rng.normal(0, 1.0, (600, 3))
    ours = TriangleGrid(v, t).segments_free(a, b, 0.05, 0.05)
    theirs = segments_free(raycasting_scene(v, t), a, b, 0.05, 0.05)
    assert 0.2 < theirs.mean() < 0.95  # both kinds of answer occur
    assert (ours == theirs).mean() >= 0.995, np.flatnonzero(ours != theirs)


def test_the_grid_of_a_mesh_file_is_cached_and_follows_the_file(tmp_path, monkeypatch):
    from tagmap import meshtest

    m = wall()
    p = tmp_path / "mesh.ply"
    o3d.io.write_triangle_mesh(str(p), m)
    cache = tmp_path / "cache"
    g = TriangleGrid.for_mesh_file(p, cache)
    files = list(cache.glob("mesh_grid-*.npz"))
    assert len(files) == 1
    with np.load(files[0]) as a:
        assert json.loads(str(a["stamp"]))["bytes"] == p.stat().st_size
    calls = []
    real = meshtest.read_ply
    monkeypatch.setattr(meshtest, "read_ply", lambda path: calls.append(path) or real(path))
    again = TriangleGrid.for_mesh_file(p, cache)  # from the cache: the file is not read
    assert calls == [] and (again.segments_free(A, B) == g.segments_free(A, B)).all()
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a changed file is read again
    TriangleGrid.for_mesh_file(p, cache)
    assert calls == [p]
