"""Meshes: TSDF fusion on real RGB-D and on a constructed plane, Poisson on constructed points,
empty results refused, atomic PLY output."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import open3d as o3d
import pytest
from PIL import Image

from tagmap.depth import load_depth_m, make_raycasting_scene, raycast_depth
from tagmap.errors import TagmapError
from tagmap.frames import Frame, FrameTable
from tagmap.ingest import ingest_scene
from tagmap.mesh import build_mesh, poisson_mesh, read_mesh, sfm_points_with_viewers, write_mesh_atomic
from tagmap.viewpoints import Intrinsics

K = Intrinsics(100.0, 100.0, 80.0, 60.0, 160, 120)


def _pose(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def test_tsdf_on_sevenscenes_matches_sensor_depth(sevenscenes):
    frames = ingest_scene(sevenscenes, stride=20, progress=False)  # 10 frames, GT poses + depth
    mesh = build_mesh(frames, voxel_size_m=0.03, progress=False)
    assert len(mesh.triangles) > 5000 and mesh.has_vertex_colors()
    # Render the mesh from a fused viewpoint: where both exist, it agrees with that frame's sensor depth.
    scene = make_raycasting_scene(mesh)
    f = frames[4]
    rendered = raycast_depth(scene, f.T_world_cam, f.intrinsics, max_width=640)
    sensor = load_depth_m(f.depth_path, 1000.0)
    both = (rendered > 0) & (sensor > 0)
    assert both.mean() > 0.5
    assert np.median(np.abs(rendered[both] - sensor[both])) < 0.02


def test_tsdf_of_a_constructed_plane(tmp_path):
    frames = []
    for i, x in enumerate((-0.2, 0.0, 0.2)):
        Image.fromarray(np.full((120, 160), 2000, np.uint16)).save(tmp_path / f"{i}.png")  # plane at 2 m
        Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(tmp_path / f"{i}.jpg")
        frames.append(Frame(str(i), str(tmp_path / f"{i}.jpg"), str(tmp_path / f"{i}.png"), None, _pose((x, 0, 0)), K))
    table = FrameTable(frames, depth_scale=1000.0)
    mesh = build_mesh(table, voxel_size_m=0.02, progress=False)
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 100
    assert np.abs(v[:, 2] - 2.0).max() < 0.02  # within a voxel of the plane
    assert v[:, 0].min() < -1.5 and v[:, 0].max() > 1.5  # 0.8 * 2 m half-width plus the baseline
    # depth beyond the cap: nothing to fuse -> an error, not an empty output
    with pytest.raises(TagmapError, match="tsdf mesh is empty"):
        build_mesh(table, depth_max_m=1.0, progress=False)


def test_poisson_on_points_of_a_sphere_seen_from_inside():
    rng = np.random.default_rng(0)
    dirs = rng.standard_normal((4000, 3))
    pts = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)  # unit sphere, a "room" seen from inside
    viewers = np.zeros_like(pts) + rng.uniform(-0.2, 0.2, pts.shape)
    mesh = poisson_mesh(pts, viewers, poisson_depth=6)
    r = np.linalg.norm(np.asarray(mesh.vertices), axis=1)
    assert len(mesh.triangles) > 500
    assert np.median(np.abs(r - 1.0)) < 0.02 and np.abs(r - 1.0).max() < 0.15
    # normals face the viewers (inwards)
    mesh.compute_vertex_normals()
    n = np.asarray(mesh.vertex_normals)
    v = np.asarray(mesh.vertices)
    assert np.mean(np.einsum("ij,ij->i", n, -v) > 0) > 0.9


def test_poisson_through_build_mesh_with_an_sfm_result():
    rng = np.random.default_rng(1)
    # a floor and a wall seen by two cameras
    floor = np.c_[rng.uniform(-1, 1, 1500), rng.uniform(0, 2, 1500), np.zeros(1500)]
    wall = np.c_[rng.uniform(-1, 1, 1500), np.full(1500, 2.0), rng.uniform(0, 1.5, 1500)]
    pts = np.vstack([floor, wall])
    poses = {"a": _pose((-0.5, 0.2, 1.2)), "b": _pose((0.5, 0.2, 1.2))}
    obs_point = np.r_[np.arange(len(pts)), np.arange(0, len(pts), 2)]
    obs_frame = np.array(["a"] * len(pts) + ["b"] * len(range(0, len(pts), 2)), dtype=object)
    sfm = SimpleNamespace(
        points_xyz=pts,
        obs_point=obs_point,
        obs_frame=obs_frame,
        poses=poses,
        intrinsics={"a": K, "b": K},
        camera_centers=lambda: {k: T[:3, 3] for k, T in poses.items()},
    )
    xyz, viewers = sfm_points_with_viewers(sfm)
    assert len(xyz) == len(pts) and np.allclose(viewers[0], poses["a"][:3, 3])
    frames = FrameTable([Frame("a", "/x/a.png"), Frame("b", "/x/b.png")])
    mesh = build_mesh(frames, sfm=sfm, poisson_depth=7, progress=False)
    v = np.asarray(mesh.vertices)
    near_surface = np.minimum(np.abs(v[:, 2]), np.abs(v[:, 1] - 2.0)) < 0.05
    assert len(mesh.triangles) > 200 and near_surface.mean() > 0.8


def test_poisson_mesh_takes_the_colours_of_the_points():
    """A map without depth showed a flat black scene: its Poisson mesh had no colours."""
    rng = np.random.default_rng(2)
    dirs = rng.standard_normal((4000, 3))
    pts = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rgb = np.where(pts[:, :1] > 0, [[220, 30, 30]], [[30, 30, 220]]).astype(np.uint8)  # red where x > 0
    mesh = poisson_mesh(pts, np.zeros_like(pts), poisson_depth=6, colours=rgb)
    assert mesh.has_vertex_colors()
    v, c = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
    far = np.abs(v[:, 0]) > 0.3
    red = c[:, 0] > c[:, 2]
    assert (red[far] == (v[far, 0] > 0)).mean() > 0.98


def test_poisson_needs_points():
    with pytest.raises(TagmapError, match="at least 50 SfM points"):
        poisson_mesh(np.zeros((10, 3)), np.ones((10, 3)))
    with pytest.raises(TagmapError, match="needs SfM points"):
        build_mesh(FrameTable([Frame("a", "/x/a.png")]), progress=False)


def test_write_mesh_atomic_round_trip(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 3.0)
    path = write_mesh_atomic(mesh, tmp_path / "mesh.ply")
    back = read_mesh(path)
    assert len(back.triangles) == 12 and np.allclose(np.asarray(back.vertices).max(0), [1, 2, 3])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.ply"]  # no temporary left
    with pytest.raises(TagmapError, match="empty mesh"):
        write_mesh_atomic(o3d.geometry.TriangleMesh(), tmp_path / "empty.ply")
    assert not (tmp_path / "empty.ply").exists()
