"""tagmap export: PLY (read back with plyfile and open3d), GLB (read back with trimesh) and a Rerun
recording (read back with rerun-sdk's own RRD reader); geometry counts and a box's corners."""

from __future__ import annotations

import json
import re
import struct
import sys

import numpy as np
import pytest
from viz_maps import N_VIEWS, PROPOSALS, make_room_map, tagmap_cli

from tagmap.viz.scene import TOP_VOTES_RGB, MapScene, box_corners

N_BOXES = sum(len(v) for v in PROPOSALS.values())


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return make_room_map(tmp_path_factory.mktemp("room") / "map")


@pytest.fixture(scope="module")
def graph(room):
    g = MapScene.open(room).pose_graph()
    assert g is not None and len(g[1]) > 10
    return g


def corners_set(points) -> set:
    return {tuple(np.round(p, 4)) for p in np.asarray(points, dtype=float)}


def _edges(ply):
    """The edge element joined with its edge_info rows (one per edge, same order)."""
    from numpy.lib import recfunctions

    e, info = ply["edge"].data, ply["edge_info"].data
    assert len(e) == len(info)
    return recfunctions.merge_arrays([e, info], flatten=True)


def test_ply_loads_in_trimesh_with_its_boxes(room, graph, tmp_path):
    """trimesh refused the edge element with extra properties ("edges are not (n, 2)")."""
    import trimesh

    out = tmp_path / "map.ply"
    assert tagmap_cli("export", room, "--format", "ply", "-o", out).returncode == 0
    from trimesh.exchange.ply import load_ply

    loaded = trimesh.load(str(out), process=False)  # the mesh, with its colours
    assert isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == len(MapScene.open(room).mesh().triangles)
    with open(out, "rb") as fh:
        parsed = load_ply(fh)
    # the edges as line entities: every box, frustum and pose-graph edge
    assert sum(len(e.points) - 1 for e in parsed["entities"]) == 12 * N_BOXES + 8 * N_VIEWS + len(graph[1])


def test_ply_round_trip(room, graph, tmp_path):
    from plyfile import PlyData

    out = tmp_path / "map.ply"
    proc = tagmap_cli("export", room, "--format", "ply", "-o", out)
    assert proc.returncode == 0, proc.stderr
    ply = PlyData.read(str(out))
    mesh = MapScene.open(room).mesh()
    n_mesh_v, n_mesh_f = len(mesh.vertices), len(mesh.triangles)
    v, f = ply["vertex"].data, ply["face"].data
    e = _edges(ply)
    assert ply["edge"].data.dtype.names == ("vertex1", "vertex2")  # the form other tools read
    assert len(v) == n_mesh_v + 8 * N_BOXES + 5 * N_VIEWS + len(graph[0])
    assert len(f) == n_mesh_f
    kinds = np.bincount(e["kind"], minlength=4)
    assert kinds.tolist() == [12 * N_BOXES, 8 * N_VIEWS, len(graph[1]), 0]
    # header comments map box index -> proposal id
    ids = {
        int(m.group(1)): m.group(2)
        for m in (re.match(r"box (\d+): (.+) \(tag .+, votes \d+\)$", c) for c in ply.comments)
        if m
    }
    assert sorted(ids.values()) == sorted(pid for rows in PROPOSALS.values() for pid, _, _ in rows)
    for index, pid in ids.items():
        box = next(b for rows in PROPOSALS.values() for p, _, b in rows if p == pid)
        sel = e[e["box_index"] == index]
        assert len(sel) == 12
        ends = np.r_[sel["vertex1"], sel["vertex2"]]
        pts = np.column_stack([v["x"][ends], v["y"][ends], v["z"][ends]])
        assert corners_set(pts) == corners_set(box_corners(box)), pid
        if pid == "chair#0":  # most votes of its tag: red
            assert (sel["red"][0], sel["green"][0], sel["blue"][0]) == TOP_VOTES_RGB
    assert (e["box_index"][e["kind"] != 0] == -1).all()
    import open3d as o3d  # another reader: the mesh part loads as a triangle mesh

    back = o3d.io.read_triangle_mesh(str(out))
    assert len(back.triangles) == n_mesh_f


def test_glb_round_trip(room, graph, tmp_path):
    import trimesh

    out = tmp_path / "map.glb"
    proc = tagmap_cli("export", room, "--format", "glb", "-o", out)
    assert proc.returncode == 0, proc.stderr
    scene = trimesh.load(str(out), force="scene")
    names = set(scene.graph.nodes_geometry)
    ids = {pid for rows in PROPOSALS.values() for pid, _, _ in rows}
    assert ids | {"frusta", "pose_graph", "mesh"} == names
    box = PROPOSALS["sofa"][0][2]
    geom = scene.geometry[scene.graph["sofa#0"][1]]
    assert corners_set(geom.vertices) == corners_set(box_corners(box))
    assert len(scene.geometry[scene.graph["frusta"][1]].vertices) == 5 * N_VIEWS
    assert len(scene.geometry[scene.graph["mesh"][1]].faces) == len(MapScene.open(room).mesh().triangles)
    # the root node turns the world's +z up onto glTF's +Y
    T = scene.graph["sofa#0"][0]
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 1, 0], atol=1e-9)
    # node extras carry tag and votes (read from the GLB's JSON chunk)
    data = out.read_bytes()
    doc = json.loads(data[20 : 20 + struct.unpack("<I", data[12:16])[0]])
    node = next(n for n in doc["nodes"] if n.get("name") == "chair#0")
    assert node["extras"] == {
        "tag": "chair",
        "proposal_id": "chair#0",
        "votes": 8,
        "box": list(PROPOSALS["chair"][0][2]),
    }


def test_export_of_one_tag(room, tmp_path):
    from plyfile import PlyData

    out = tmp_path / "sofa.ply"
    proc = tagmap_cli("export", room, "--format", "ply", "-o", out, "--tag", "SOFA", "--no-mesh")
    assert proc.returncode == 0, proc.stderr
    ply = PlyData.read(str(out))
    e = _edges(ply)
    assert (e["kind"] == 0).sum() == 12 and (e["kind"] == 1).sum() == 8 * 7  # sofa: 1 box, seen by 7 views
    assert len(ply["face"].data) == 0


def rrd_entities(path) -> dict[str, dict]:
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            cols[name] = batch.column(name).to_pylist()
    return out


def test_rrd_round_trip(room, graph, tmp_path):
    pytest.importorskip("rerun")  # installed by make setup (the tagmap[rerun] extra)
    out = tmp_path / "map.rrd"
    proc = tagmap_cli("export", room, "--format", "rrd", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert f"{N_VIEWS} cameras ({N_VIEWS - 1} with thumbnails)" in proc.stderr  # one image is missing
    ents = rrd_entities(out)
    chairs = ents["/world/proposals/chair"]
    assert chairs["Boxes3D:labels"][0] == ["chair#0", "chair#1"]
    box = PROPOSALS["chair"][0][2]
    np.testing.assert_allclose(chairs["Boxes3D:centers"][0][0], np.add(box[:3], box[3:]) / 2, atol=1e-6)
    np.testing.assert_allclose(chairs["Boxes3D:half_sizes"][0][0], np.subtract(box[3:], box[:3]) / 2, atol=1e-6)
    assert chairs["votes"][0] == [8, 2]
    assert ents["/world/proposals/coffee\\ table"]["Boxes3D:labels"][0] == ["coffee table#0"]  # escaped entity path
    cams = [k for k in ents if re.fullmatch(r"/world/cameras/v\d+", k)]
    images = [k for k in ents if re.fullmatch(r"/world/cameras/v\d+/image", k)]
    assert len(cams) == N_VIEWS and len(images) == N_VIEWS - 1
    pin = ents["/world/cameras/v0"]
    assert pin["Pinhole:resolution"][0][0] == [160, 120]  # the thumbnail's size (160 px wide)
    assert len(ents["/world/mesh"]["Mesh3D:vertex_positions"][0]) == len(MapScene.open(room).mesh().vertices)
    assert len(ents["/world/pose_graph/edges"]["LineStrips3D:strips"][0]) == len(graph[1])
    assert ents["/world"]["ViewCoordinates:xyz"]  # world up +z declared


def test_rrd_without_the_extra_names_it(room, tmp_path, monkeypatch, capsys):
    from tagmap.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    assert main(["export", str(room), "--format", "rrd", "-o", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert "tagmap[rerun]" in err and "rerun-sdk" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()


def test_export_refuses_bad_arguments(room, tmp_path):
    bad = tagmap_cli("export", room, "--format", "glb", "-o", tmp_path / "x.ply")
    assert bad.returncode == 2 and "should end in .glb" in bad.stderr
    bad = tagmap_cli("export", room, "--format", "ply", "-o", tmp_path / "x.ply", "--tag", "piano")
    assert bad.returncode == 2 and "--tag 'piano'" in bad.stderr and not (tmp_path / "x.ply").exists()


def test_ply_header_stays_ascii_for_any_tag(tmp_path):
    from plyfile import PlyData

    d = make_room_map(
        tmp_path / "m",
        proposals={"café table": [("café table#0", 3, (1, 1, 0, 2, 2, 1))]},
        tag_views={"café table": range(4)},
        with_graph=False,
        with_images=False,
        with_mesh=False,
    )
    out = tmp_path / "m.ply"
    assert tagmap_cli("export", d, "--format", "ply", "-o", out).returncode == 0
    ply = PlyData.read(str(out))
    assert "box 0: caf\\xe9 table#0 (tag caf\\xe9 table, votes 3)" in ply.comments
    assert (ply["edge_info"].data["box_index"] == 0).sum() == 12
