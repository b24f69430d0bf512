"""Scan layouts detected without flags (issue 22 #2): each reader on its real sample in
../shared/data where one exists, else on files written to the format's published description
from a generated apartment (tests/layout_fixtures.py), so a convention error is a pose error."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from layout_fixtures import (
    Z_UP_TO_Y_UP,
    render,
    rotation_angle_deg,
    write_replica,
    write_scannet_sens,
    write_stray,
    write_tum,
)

from tagmap.depth import load_depth_m
from tagmap.errors import InputError
from tagmap.ingest import ingest_scene
from tagmap.readers import detect_format, reader_names
from tagmap.readers.common import describe_input
from tagmap.viewpoints import Intrinsics

NYU_K = "518.0 519.0 325.5 253.5\n"  # the sample's README (slambook2 ch5/rgbd/joinMap.cpp)


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


def _close_poses(got, want, atol=1e-6):
    for a, b in zip(got, want, strict=True):
        assert np.abs(a[:3, 3] - b[:3, 3]).max() < atol, (a, b)
        assert rotation_angle_deg(a, b) < 1e-4


def test_every_layout_reader_is_registered_as_an_input_format():
    for name in ("nyu", "tum", "replica", "hloc", "scannet", "scannet_mmdet3d", "stray"):
        assert name in reader_names()


# --- NYU / slambook2 (real sample) --------------------------------------------------------------


def test_nyu_refuses_without_intrinsics_and_uses_pose_txt(shared_data, tmp_path):
    scene = shared_data / "nyu_dining_room_slambook2"
    assert detect_format(scene) == "nyu"
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "--intrinsics-file" in _one_line(e) and "NYU/slambook2" in str(e.value)
    k = tmp_path / "k.txt"
    k.write_text(NYU_K)
    table = ingest_scene(scene, intrinsics_file=k, progress=False)
    assert table.source_format == "nyu" and len(table) == 5 and table.has_poses and table.has_depth
    assert table[0].intrinsics == Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)
    # line 1 of pose.txt by hand: t = (-0.228993, 0.00645704, 0.0287837), q = (qx, qy, qz, qw) camera-to-world
    qx, qy, qz, qw = -0.0004327, -0.113131, -0.0326832, 0.993042
    n = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    R = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    assert np.allclose(table[0].T_world_cam[:3, 3], [-0.228993, 0.00645704, 0.0287837])
    assert np.allclose(table[0].T_world_cam[:3, :3], R, atol=1e-9)
    centres = np.stack([f.T_world_cam[:3, 3] for f in table])
    assert np.linalg.norm(centres[-1] - centres[0]) < 3.0  # a walk through a dining room, not 20 m
    assert load_depth_m(table[0].depth_path, table.depth_scale).max() < 10.0  # millimetre PGM
    line = describe_input(table.extra["input"])
    assert line == (
        "input: NYU/slambook2 layout, detected (poses pose.txt, depth depth/ mm, intrinsics --intrinsics-file)"
    )
    # --input-format overrides detection and says so
    forced = ingest_scene(scene, input_format="image_folder", progress=False)
    assert forced.source_format == "image_folder" and not forced.has_poses
    assert "--input-format image_folder" in describe_input(forced.extra["input"])


# --- ScanNet mmdet3d (real sample) --------------------------------------------------------------


def test_scannet_mmdet3d_poses_are_axis_aligned(shared_data):
    scene = shared_data / "scannet_scene0000_00_mmdet3d"
    assert detect_format(scene) == "scannet_mmdet3d"
    table = ingest_scene(scene, progress=False)
    assert table.frame_ids == ["00000", "00011", "00102"] and table.has_poses and not table.has_depth
    # independently of the pickle: the sample's JSON copy of the same record
    doc = json.loads((scene / "scene0000_00_annotations.json").read_text())
    align = np.asarray(doc["axis_align_matrix_4x4"])
    assert len(doc["images"]) == 3
    for f, im in zip(table, doc["images"], strict=True):
        T = np.asarray(im["cam_to_world_scannet_frame_4x4"])
        assert Path(im["file"]).stem == f.frame_id
        assert np.allclose(f.T_world_cam, align @ T, atol=1e-5)
        assert not np.allclose(f.T_world_cam[:3, 3], T[:3, 3], atol=0.5)  # the alignment moved it
    k = table[0].intrinsics
    assert (k.width, k.height) == (1296, 968) and k.fx == pytest.approx(1169.621094)
    assert table.world_up == [0.0, 0.0, 1.0]
    # the evaluation's loader puts the images in the same (vertices') frame
    from tagmap.evaluation.scannet import read_mmdet3d

    ev = read_mmdet3d(scene / "instance_data" / "scene0000_00")
    for f, im in zip(table, ev.images):
        assert np.allclose(f.T_world_cam, im.T_world_cam, atol=1e-6)


def test_scannet_mmdet3d_pickle_naming_code_is_refused(shared_data, tmp_path):
    scene = tmp_path / "evil"
    scene.mkdir()
    (scene / "posed_images").symlink_to(shared_data / "scannet_scene0000_00_mmdet3d" / "posed_images")
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    (scene / "scannet_infos_train.pkl").write_bytes(pickle.dumps([{"img_paths": [], "evil": Evil()}]))
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "refusing to load" in _one_line(e) and "scannet_infos_train.pkl" in str(e.value)
    assert not marker.exists()


# --- hloc (real sample) and the image folder ----------------------------------------------------


def test_hloc_mapping_folder_and_image_folder_names_where_it_looked(shared_data, tmp_path):
    scene = shared_data / "sacre_coeur_hloc"
    assert detect_format(scene) == "hloc"
    table = ingest_scene(scene, progress=False)
    assert len(table) == 10 and not table.has_poses and table.source_format == "hloc"
    assert all(Path(f.image_path).parent.name == "mapping" for f in table)
    assert describe_input(table.extra["input"]).startswith("input: hloc layout, detected (images mapping/ (10)")
    empty = tmp_path / "photos"
    (empty / "pictures").mkdir(parents=True)
    (empty / "notes.txt").write_text("not an image")
    with pytest.raises(InputError) as e:
        ingest_scene(empty, progress=False)
    msg = _one_line(e)
    for folder in ("images/", "rgb/", "color/", str(empty)):
        assert folder in msg


def test_tum_sample_without_lists_is_a_plain_image_folder(shared_data):
    scene = shared_data / "tum_fr3_office_superglue"
    assert detect_format(scene) == "image_folder"
    table = ingest_scene(scene, progress=False)
    assert len(table) == 17 and not table.has_poses and not table.has_depth
    assert "images rgb/ (17)" in describe_input(table.extra["input"])


# --- layouts without a sample: written from a generated apartment ------------------------------


@pytest.fixture(scope="module")
def walk():
    return render(Intrinsics(140.0, 140.0, 80.0, 60.0, 160, 120), depth_scale=0.5)


def test_tum_association_poses_and_depth_scale(walk, tmp_path):
    scene = tmp_path / "rgbd_dataset_freiburg3_fixture"
    write_tum(scene, walk)
    assert detect_format(scene) == "tum"
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "--intrinsics-file" in _one_line(e)
    k = tmp_path / "k.json"
    k.write_text(json.dumps({"fx": 140.0, "fy": 140.0, "cx": 80.0, "cy": 60.0}))
    table = ingest_scene(scene, intrinsics_file=k, progress=False)
    assert len(table) == len(walk.poses) - 1 and table.extra["unassociated"] == 1  # last colour frame: no depth
    _close_poses([f.T_world_cam for f in table], walk.poses[:-1], atol=2e-6)  # the nearest stamp, not the decoy
    assert table.depth_scale == 5000.0
    for f, want in zip(table, walk.depth_m):
        got = load_depth_m(f.depth_path, table.depth_scale)
        assert np.abs(got - want)[want > 0].max() < 2e-4


def test_replica_nice_slam_camera_poses_and_depth(tmp_path):
    nice = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680).scaled(240, 136)  # the config's camera at 1/5
    walk = render(nice)
    scene = write_replica(tmp_path / "room0", walk)
    assert detect_format(scene) == "replica"
    table = ingest_scene(scene, progress=False)
    _close_poses([f.T_world_cam for f in table], walk.poses)
    k = table[0].intrinsics
    assert (k.width, k.height) == (240, 136) and k.fx == pytest.approx(120.0) and k.cx == pytest.approx(119.9)
    assert table.depth_scale == 6553.5
    got = load_depth_m(table[2].depth_path, table.depth_scale)
    assert np.abs(got - walk.depth_m[2])[walk.depth_m[2] > 0].max() < 1e-4


def test_scannet_sens_export_axis_alignment_and_lost_tracking(walk, tmp_path):
    c, s = np.cos(0.4), np.sin(0.4)
    align = np.array([[c, -s, 0, 1.5], [s, c, 0, -2.0], [0, 0, 1, -0.05], [0, 0, 0, 1.0]])
    scene = write_scannet_sens(tmp_path / "scene0999_00", walk, align, lost=3)
    assert detect_format(scene) == "scannet"
    table = ingest_scene(scene, progress=False)
    assert [d.frame_id for d in table.dropped] == ["3"] and "-inf" in table.dropped[0].reason
    want = [T for i, T in enumerate(walk.poses) if i != 3]
    _close_poses([f.T_world_cam for f in table], want)  # align @ stored = the generator's frame
    assert table[0].intrinsics == walk.intrinsics and table.depth_scale == 1000.0
    assert "axisAlignment of scene0999_00.txt" in describe_input(table.extra["input"])


def test_stray_scanner_arkit_poses_video_and_confidence(walk, tmp_path):
    scene = write_stray(tmp_path / "7c3e1a", walk, low_confidence_box=(0, 0, 20, 15))
    assert detect_format(scene) == "stray"
    table = ingest_scene(scene, work_dir=tmp_path / "work", stride=2, progress=False)
    assert table.frame_ids == ["000000", "000002", "000004"]  # only the selected frames are decoded
    assert sorted(p.name for p in (tmp_path / "work" / "rgb").iterdir()) == ["000000.jpg", "000002.jpg", "000004.jpg"]
    _close_poses([f.T_world_cam for f in table], [Z_UP_TO_Y_UP @ walk.poses[i] for i in (0, 2, 4)], atol=1e-5)
    assert table.world_up == [0.0, 1.0, 0.0]
    assert np.allclose(Z_UP_TO_Y_UP[:3, :3] @ [0, 0, 1.0], table.world_up)
    assert table[0].intrinsics == walk.intrinsics
    from PIL import Image

    decoded = np.asarray(Image.open(table[1].image_path), dtype=np.float64)
    assert np.abs(decoded - walk.rgb[2]).mean() < 8.0  # HEVC round trip
    depth = load_depth_m(table[0].depth_path, table.depth_scale)
    assert np.all(depth[:15, :20] == 0)  # confidence 0 -> invalid
    ref = walk.depth_m[0]
    assert np.abs(depth - ref)[15:, 20:][ref[15:, 20:] > 0].max() < 1e-3


# --- given poses without depth: triangulation with the poses fixed, else the default far plane ---


def test_triangulation_with_fixed_poses_gives_metric_points(tmp_path):
    from tagmap.frames import Frame, FrameTable
    from tagmap.sfm.triangulate import triangulate_known_poses

    walk = render(Intrinsics(260.0, 260.0, 160.0, 120.0, 320, 240), n_frames=8, seed=5)
    frames = []
    for i, T in enumerate(walk.poses):
        path = tmp_path / "images" / f"{i}.png"
        path.parent.mkdir(exist_ok=True)
        from PIL import Image

        Image.fromarray(walk.rgb[i]).save(path)
        frames.append(Frame(str(i), str(path), T_world_cam=T, intrinsics=walk.intrinsics))
    table = FrameTable(frames=frames, scene_dir=str(tmp_path))
    result = triangulate_known_poses(table, tmp_path / "work")
    assert len(result.points_xyz) > 200
    for fid, T in result.poses.items():  # poses untouched
        assert np.array_equal(T, walk.poses[int(fid)])
    # every point lies on the rendered surface: its z-depth matches the rendered depth at its pixel
    errors = []
    for fid, pts in result.points_by_frame().items():
        T, K, depth = walk.poses[int(fid)], walk.intrinsics, walk.depth_m[int(fid)]
        cam = (pts - T[:3, 3]) @ T[:3, :3]
        u = np.floor(cam[:, 0] / cam[:, 2] * K.fx + K.cx).astype(int)
        v = np.floor(cam[:, 1] / cam[:, 2] * K.fy + K.cy).astype(int)
        ok = (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        ref = depth[v[ok], u[ok]]
        errors.append(np.abs(cam[ok, 2] - ref)[ref > 0] / ref[ref > 0])
    assert np.median(np.concatenate(errors)) < 0.02


def test_scannet_sample_builds_with_the_default_far_plane(shared_data, tmp_path):
    """The plain build of the three posed images: poses from the pickle (SfM skipped), too few
    triangulated points for a mesh, so the far planes stand in and the default far plane is recorded."""
    from tagmap.depth import DEFAULT_FAR_M
    from tagmap.driver import build_map
    from tagmap.mapdir.artifacts import read_viewpoints

    scene = shared_data / "scannet_scene0000_00_mmdet3d"
    out = build_map(scene, tmp_path / "out", note=lambda m: None)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["scene"]["input"]["layout"] == "ScanNet mmdet3d posed_images"
    assert manifest["scene"]["input"]["detected"] is True
    assert manifest["scale"]["source"] == "given" and manifest["scale"]["sfm_ran"] is False
    assert manifest["conventions"]["world_up"]["vector"] == [0.0, 0.0, 1.0]
    vps = read_viewpoints(out / "viewpoints.parquet")
    table = ingest_scene(scene, progress=False)
    for i, vid in enumerate(vps.viewpoint_id):
        assert np.allclose(vps.T_world_cam[i], table.by_id(str(vid)).T_world_cam, atol=1e-9)
    if manifest["depth"]["sources"] == ["default_far"]:  # the three views barely overlap
        assert manifest["depth"]["default_far_m"] == DEFAULT_FAR_M
        assert np.allclose(vps.far_m, DEFAULT_FAR_M) and vps.kept.all()
    else:
        assert set(manifest["depth"]["sources"]) <= {"sfm_points", "mesh_raycast", "default_far"}
