"""Depth statistics: hand-computed values, each source (sensor, mesh raycast, SfM points), far cap."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from PIL import Image

from tagmap.depth import camera_depths, depth_statistics, load_depth_m, viewpoint_depth_stats
from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.ingest import ingest_scene
from tagmap.viewpoints import Intrinsics

K = Intrinsics(100.0, 100.0, 80.0, 60.0, 160, 120)


def _plane_mesh(z: float, half: float = 50.0) -> o3d.geometry.TriangleMesh:
    """A large square in the plane Z = z (world), facing -z."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    )


def _pose(t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def test_depth_statistics_by_hand():
    d = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, np.nan]])
    s = depth_statistics(d)
    assert s["mean"] == pytest.approx(2.5) and s["median"] == pytest.approx(2.5)
    assert s["p80"] == pytest.approx(3.4)  # linear interpolation between 3 and 4
    assert s["valid_fraction"] == pytest.approx(4 / 6)
    empty = depth_statistics(np.zeros((4, 4)))
    assert np.isnan(empty["mean"]) and empty["valid_fraction"] == 0.0


def test_load_depth_m_scale_cap_and_errors(tmp_path):
    raw = np.array([[0, 1500], [4000, 65535]], dtype=np.uint16)
    Image.fromarray(raw).save(tmp_path / "d.png")
    d = load_depth_m(tmp_path / "d.png", 1000.0)
    assert d.dtype == np.float32 and np.allclose(d, [[0, 1.5], [4.0, 65.535]])
    assert np.allclose(load_depth_m(tmp_path / "d.png", 1000.0, depth_max_m=5.0), [[0, 1.5], [4.0, 0]])
    np.save(tmp_path / "m.npy", np.array([[1.25, np.nan], [-1.0, 2.0]], dtype=np.float32))
    assert np.allclose(load_depth_m(tmp_path / "m.npy", 1.0), [[1.25, 0], [0, 2.0]])
    (tmp_path / "bad.png").write_bytes(b"garbage")
    with pytest.raises(InputError, match="bad.png: not a readable image file.*re-export the depth map"):
        load_depth_m(tmp_path / "bad.png")


def test_sensor_source_on_sevenscenes_and_far_cap(sevenscenes):
    frames = ingest_scene(sevenscenes, stride=50, progress=False)
    stats = viewpoint_depth_stats(frames, progress=False)
    assert set(stats) == set(frames.frame_ids)
    for f in frames:
        s = stats[f.frame_id]
        expected = depth_statistics(load_depth_m(f.depth_path, 1000.0))
        assert s.source == "sensor"
        assert s.median == pytest.approx(expected["median"]) and s.p80 == pytest.approx(expected["p80"])
        assert 0.5 < s.median < 4.5 and 0.7 < s.valid_fraction <= 1.0  # Kinect indoors: up to ~22 % invalid here
        assert s.far_m == pytest.approx(s.p80)
    capped = viewpoint_depth_stats(frames, far_cap_m=1.0, progress=False)
    assert all(s.far_m == 1.0 for s in capped.values())


def test_mesh_raycast_source_on_a_plane():
    mesh = _plane_mesh(2.0)
    frames = [
        Frame("a", "/x/a.png", T_world_cam=_pose(), intrinsics=K),
        Frame("b", "/x/b.png", T_world_cam=_pose((0.3, 0.0, -1.0)), intrinsics=K),
    ]
    stats = viewpoint_depth_stats(frames, mesh=mesh, progress=False)
    assert stats["a"].source == "mesh_raycast"
    assert stats["a"].median == pytest.approx(2.0, abs=1e-5) and stats["a"].mean == pytest.approx(2.0, abs=1e-5)
    assert stats["a"].valid_fraction == 1.0
    assert stats["b"].median == pytest.approx(3.0, abs=1e-5)  # z-depth, not ray length


def test_mesh_raycast_z_depth_of_tilted_camera():
    # Camera rotated 45 degrees about y: the plane Z=2 is hit at z-depth varying across the image,
    # the centre pixel's ray travels 2*sqrt(2) and its z-depth is the same (it is the optical axis).
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    T = _pose()
    T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    stats = viewpoint_depth_stats(
        [Frame("t", "/x/t.png", T_world_cam=T, intrinsics=K)], mesh=_plane_mesh(2.0), raycast_width=161, progress=False
    )
    assert stats["t"].source == "mesh_raycast"
    assert stats["t"].median == pytest.approx(2 * np.sqrt(2), rel=0.03)


def test_sfm_points_source_and_none():
    frames = [Frame("a", "/x/a.png", T_world_cam=_pose((0, 0, -1.0)), intrinsics=K), Frame("z", "/x/z.png")]
    pts = np.array([[0, 0, 0.0], [0.1, 0, 1.0], [0, 0.2, 2.0], [0, 0, 3.0], [0.5, 0.5, 4.0]])  # z-depths 1..5
    stats = viewpoint_depth_stats(frames, sfm_points={"a": pts}, progress=False)
    assert stats["a"].source == "sfm_points"
    assert stats["a"].median == pytest.approx(3.0) and stats["a"].mean == pytest.approx(3.0)
    assert stats["a"].p80 == pytest.approx(4.2)
    assert stats["z"].source == "none" and np.isnan(stats["z"].median) and np.isnan(stats["z"].far_m)
    assert np.allclose(camera_depths(pts, _pose((0, 0, -1.0))), [1, 2, 3, 4, 5])


def test_sensor_beats_mesh_and_table_scale(tmp_path):
    Image.fromarray(np.full((12, 16), 700, np.uint16)).save(tmp_path / "d.png")
    table = FrameTable(
        [Frame("a", "/x/a.png", depth_path=str(tmp_path / "d.png"), T_world_cam=_pose(), intrinsics=K)],
        depth_scale=500.0,
    )
    stats = viewpoint_depth_stats(table, mesh=_plane_mesh(2.0), progress=False)
    assert stats["a"].source == "sensor" and stats["a"].median == pytest.approx(1.4)


def test_surface_grids_from_sensor_depth_and_mesh_raycast_but_not_sfm_points(tmp_path):
    from tagmap.surface import GridLayout, decode_depth_grid

    Image.fromarray(np.full((12, 16), 1400, np.uint16)).save(tmp_path / "d.png")
    frames = [
        Frame("s", "/x/s.png", depth_path=str(tmp_path / "d.png"), T_world_cam=_pose(), intrinsics=K),
        Frame("m", "/x/m.png", T_world_cam=_pose(), intrinsics=K),
        Frame("p", "/x/p.png", T_world_cam=_pose((0, 0, -1.0)), intrinsics=K),
    ]
    pts = np.array([[0, 0, 0.0], [0.1, 0, 1.0]])
    stats = viewpoint_depth_stats(
        frames, mesh=None, sfm_points={"p": pts}, progress=False, grid_layout=GridLayout(4, 3, (0, 100))
    )
    _, g = decode_depth_grid(stats["s"].depth_grid)
    assert g.shape == (2, 3, 4) and np.allclose(g, 1.4, atol=0.04)
    assert stats["m"].depth_grid is None and stats["p"].depth_grid is None  # no image: no grid
    meshed = viewpoint_depth_stats(frames[1:2], mesh=_plane_mesh(2.0), progress=False, grid_layout=GridLayout())
    _, g = decode_depth_grid(meshed["m"].depth_grid)
    assert np.allclose(g, 2.0, atol=0.04)
    assert viewpoint_depth_stats(frames[:1], progress=False)["s"].depth_grid is None  # off unless asked
