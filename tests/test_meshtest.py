"""Free-line tests in numpy (``tagmap.meshtest``): the wall's known answers, PLY files as open3d
writes them (binary and ASCII) and broken ones refused in one line, the same answers as open3d's
ray casts on a real TSDF mesh of 7-Scenes, and the manifest check of a published mesh, done once."""

from __future__ import annotations

import json
import os

import numpy as np
import open3d as o3d
import pytest

from tagmap.errors import InputError
from tagmap.meshtest import TriangleSet, read_ply
from tagmap.raycast import raycasting_scene, segments_free


def wall():
    m = o3d.geometry.TriangleMesh.create_box(0.1, 2.0, 2.0)  # x in [0.95, 1.05]
    m.translate([0.95, -1.0, 0.0])
    return m


A = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
B = np.array([[2.0, 0.0, 1.0], [0.9, 0.0, 1.0], [0.97, 0.0, 1.0], [2.0, 1.5, 1.0]])


def test_wall_blocks_and_tolerances_forgive_the_ends():
    m = wall()
    g = TriangleSet(np.asarray(m.vertices), np.asarray(m.triangles))
    # through the wall; stops short; ends 2 cm inside the wall's face; crosses it obliquely
    np.testing.assert_array_equal(g.segments_free(A, B), [False, True, False, False])
    np.testing.assert_array_equal(g.segments_free(A, B, end_tolerance_m=0.05), [False, True, True, False])
    np.testing.assert_array_equal(g.segments_free([[0.9, 0, 1]], [[1.0, 0, 1]], 0.05, 0.05), [True])
    # coarse pieces (one per segment) give the same answers
    np.testing.assert_array_equal(
        TriangleSet(np.asarray(m.vertices), np.asarray(m.triangles), cell_m=10.0).segments_free(A, B),
        g.segments_free(A, B),
    )
    assert TriangleSet(np.zeros((0, 3)), np.zeros((0, 3), int)).segments_free(A, B).all()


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
    ours = TriangleSet(v, t).segments_free(a, b, 0.05, 0.05)
    theirs = segments_free(raycasting_scene(v, t), a, b, 0.05, 0.05)
    assert 0.2 < theirs.mean() < 0.95  # both kinds of answer occur
    assert (ours == theirs).mean() >= 0.995, np.flatnonzero(ours != theirs)


def test_a_published_mesh_is_checked_once_and_again_when_it_changes(tmp_path, monkeypatch):
    """The first read checks mesh.ply against the manifest's sha256 and records it in the cache
    folder; later processes trust the record while the file keeps its size and modification time;
    a changed file is checked again (and a changed mesh is refused). Nothing else is cached."""
    from tagmap.mapdir import integrity

    m = wall()
    p = tmp_path / "mesh.ply"
    o3d.io.write_triangle_mesh(str(p), m)
    data = p.read_bytes()
    manifest = {"files": {"mesh.ply": {"bytes": len(data), "sha256": integrity.sha256_bytes(data)}}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    cache = tmp_path / "cache"
    calls = []
    real = integrity.check_file
    monkeypatch.setattr(integrity, "check_file", lambda *a: calls.append(a[0]) or real(*a))
    g = TriangleSet.for_mesh_file(p, cache)
    record = f"mesh_checked-{manifest['files']['mesh.ply']['sha256'][:16]}.json"
    assert calls == [p] and [f.name for f in cache.iterdir()] == [record]
    again = TriangleSet.for_mesh_file(p, cache)  # recorded: not hashed again
    assert calls == [p] and (again.segments_free(A, B) == g.segments_free(A, B)).all()
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a touched file is checked again
    TriangleSet.for_mesh_file(p, cache)
    assert calls == [p, p]
    p.write_bytes(data[:-4] + bytes(255 - c for c in data[-4:]))  # same size, other bytes: refused
    with pytest.raises(integrity.MixedMapError, match="does not match manifest.json"):
        TriangleSet.for_mesh_file(p, cache)
