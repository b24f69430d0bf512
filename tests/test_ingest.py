"""Ingest: every input format into one frame table, and bad input rejected with one clear line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable, read_frame_table, write_frame_table
from tagmap.ingest import ingest_scene, orthonormalize_pose
from tagmap.readers import detect_format
from tagmap.readers.common import read_intrinsics_file
from tagmap.viewpoints import Intrinsics, check_rigid

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


# --- helpers: tiny constructed scenes ----------------------------------------------------------


def _rgb(w: int = 64, h: int = 48, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _pose(tx: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = tx
    return T


def make_sevenscenes(
    root: Path, n: int = 3, w: int = 64, h: int = 48, depth_size: tuple[int, int] | None = None
) -> Path:
    """A 7-Scenes-style folder: colour PNGs, uint16 mm depth, camera-to-world pose files, K file."""
    root.mkdir(parents=True, exist_ok=True)
    dw, dh = depth_size or (w, h)
    for i in range(n):
        stem = f"frame-{i:06d}"
        Image.fromarray(_rgb(w, h, i)).save(root / f"{stem}.color.png")
        Image.fromarray(np.full((dh, dw), 1500 + 100 * i, dtype=np.uint16)).save(root / f"{stem}.depth.png")
        np.savetxt(root / f"{stem}.pose.txt", _pose(0.1 * i))
    np.savetxt(root / "camera-intrinsics.txt", np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]))
    return root


def _only_message(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, "errors are one line"
    return msg


# --- real data -----------------------------------------------------------------------------------


def test_sevenscenes_ingest_gt_poses_and_depth(sevenscenes, tmp_path):
    table = ingest_scene(sevenscenes, stride=10, progress=False)
    assert table.source_format == "7scenes"
    assert len(table) == 20 and table.has_poses and table.has_depth
    assert table.depth_scale == 1000.0
    f = table[1]
    assert f.frame_id == "frame-000050"
    assert Path(f.image_path).is_absolute() and Path(f.image_path).name == "frame-000050.color.jpg"
    assert f.intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
    raw = np.loadtxt(sevenscenes / "frames" / "frame-000050.pose.txt")
    assert np.abs(f.T_world_cam - raw).max() < 1e-3  # taken as camera-to-world, only re-orthonormalised
    assert np.allclose(f.T_world_cam[:3, 3], raw[:3, 3])
    assert check_rigid(f.T_world_cam) is None  # exactly rigid after ingest
    # JSON round trip (what the Luigi ingest stage writes)
    path = write_frame_table(tmp_path / "frames.json", table)
    again = read_frame_table(path)
    assert again.to_json() == table.to_json()
    assert np.array_equal(again[1].T_world_cam, f.T_world_cam)
    assert again[1].intrinsics == f.intrinsics


def test_maupertuis_colmap_text_model(shared_data):
    scene = shared_data / "maupertuis_colmap_kapture"
    assert detect_format(scene) == "colmap"
    table = ingest_scene(scene, progress=False)
    assert table.source_format == "colmap"
    assert table.frame_ids == ["00", "01", "02", "03"]
    assert all(Path(f.image_path).is_file() for f in table)
    assert all(f.intrinsics == Intrinsics(1847.53, 1847.53, 959.5, 539.5, 1919, 1079) for f in table)
    # By hand from images.txt: centre = -R^T t with R from the (qw, qx, qy, qz) quaternion.
    lines = [x for x in (scene / "sparse" / "images.txt").read_text().splitlines() if x and not x.startswith("#")]
    for line in lines[::2]:
        tok = line.split()
        qw, qx, qy, qz, tx, ty, tz = map(float, tok[1:8])
        R = np.array(
            [
                [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
            ]
        )
        f = table.by_id(tok[9].rsplit(".", 1)[0])
        assert np.allclose(f.T_world_cam[:3, 3], -R.T @ np.array([tx, ty, tz]), atol=1e-4)
        assert np.allclose(f.T_world_cam[:3, :3], R.T, atol=1e-4)
    assert table.extra["colmap_points3D"] == 1039


def test_nerfstudio_fixture_reproduces_sevenscenes_poses(sevenscenes, tmp_path):
    gt = ingest_scene(sevenscenes, stride=25, progress=False)
    scene = tmp_path / "ns"
    scene.mkdir()
    (scene / "frames").symlink_to(Path(gt[0].image_path).parent)  # paths must stay inside the scene folder
    doc = {
        "camera_model": "OPENCV",
        "fl_x": 585.0,
        "fl_y": 585.0,
        "cx": 320.0,
        "cy": 240.0,
        "w": 640,
        "h": 480,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": [
            {
                "file_path": f"frames/{Path(f.image_path).name}",
                "depth_file_path": f"frames/{Path(f.depth_path).name}",
                "transform_matrix": (f.T_world_cam @ GL_TO_CV).tolist(),
            }  # OpenCV -> OpenGL axes
            for f in gt
        ],
    }
    (scene / "transforms.json").write_text(json.dumps(doc))
    table = ingest_scene(scene, progress=False)
    assert table.source_format == "nerfstudio" and len(table) == len(gt) == 8
    assert table[0].frame_id == "frame-000000.color"  # the file stem
    for a, b, entry in zip(table, gt, doc["frames"]):
        assert np.allclose(a.T_world_cam, b.T_world_cam, atol=1e-12)
        assert Path(a.image_path).resolve() == Path(b.image_path).resolve()
        assert a.intrinsics == b.intrinsics
        # the OpenCV optical axis (+z) is the OpenGL camera's backward axis negated
        assert np.allclose(a.T_world_cam[:3, 2], -np.asarray(entry["transform_matrix"])[:3, 2])
    assert table.depth_scale == 1000.0 and table.has_depth


def test_nerfstudio_ns_process_data_distortion_on_raw_7scenes_poses(sevenscenes, tmp_path):
    """Issue 22 #5: OPENCV distortion as ns-process-data writes it, on 7-Scenes' own pose files
    (KinectFusion rotations are non-orthonormal by up to 5e-4), used to fail with "undistortion
    moved frame frame-000702.color's camera; report this"."""
    frames_dir = sevenscenes / "frames"
    scene = tmp_path / "ns"
    scene.mkdir()
    (scene / "frames").symlink_to(frames_dir)
    stems = sorted(p.name.split(".color")[0] for p in frames_dir.glob("*.color.jpg"))[::25]
    raw = {s: np.loadtxt(frames_dir / f"{s}.pose.txt") for s in stems}
    doc = {
        "camera_model": "OPENCV",
        **{"fl_x": 585.0, "fl_y": 585.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480},
        **{"k1": 0.02, "k2": -0.005, "p1": 5e-4, "p2": -3e-4},
        "frames": [
            {"file_path": f"frames/{s}.color.jpg", "transform_matrix": (raw[s] @ GL_TO_CV).tolist()} for s in stems
        ],
    }
    assert max(np.abs(T[:3, :3] @ T[:3, :3].T - np.eye(3)).max() for T in raw.values()) > 1e-6  # not orthonormal
    (scene / "transforms.json").write_text(json.dumps(doc))
    table = ingest_scene(scene, undistort_dir=tmp_path / "u", progress=False)
    assert len(table) == len(stems) and table.extra["undistorted_from"] == ["OPENCV"]
    for f, s in zip(table, stems):
        assert np.allclose(f.T_world_cam, orthonormalize_pose(raw[s]), atol=1e-9)
        assert Path(f.image_path).is_file() and Path(f.image_path).is_relative_to(tmp_path / "u")
    k = table[0].intrinsics
    assert (k.width, k.height) == Image.open(table[0].image_path).size


def test_nerfstudio_camera_angle_and_distortion(tmp_path):
    scene = tmp_path / "ns"
    (scene / "images").mkdir(parents=True)
    Image.fromarray(_rgb(80, 60)).save(scene / "images" / "a.png")
    doc = {
        "camera_angle_x": 2 * np.arctan(40 / 100.0),
        "frames": [{"file_path": "images/a", "transform_matrix": np.eye(4).tolist()}],
    }
    (scene / "transforms.json").write_text(json.dumps(doc))
    table = ingest_scene(scene, progress=False)
    k = table[0].intrinsics
    assert (k.width, k.height) == (80, 60) and k.fx == pytest.approx(100.0) and k.fy == pytest.approx(100.0)
    assert np.allclose(table[0].T_world_cam, GL_TO_CV)
    # distortion: undistorted like COLMAP input (tests/test_trust.py); unknown models are refused
    doc["k1"] = 0.1
    doc["camera_model"] = "EQUIRECTANGULAR"
    (scene / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="transforms.json: camera_model 'EQUIRECTANGULAR' with distortion"):
        ingest_scene(scene, progress=False)
    doc["k1"] = "big"
    (scene / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="distortion k1='big' is not a number"):
        ingest_scene(scene, progress=False)


def test_image_folder_with_intrinsics_file(shared_data, tmp_path):
    rgb = shared_data / "tum_fr3_office_superglue" / "rgb"
    k_file = tmp_path / "tum.json"
    k_file.write_text(json.dumps({"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6}))
    table = ingest_scene(rgb, intrinsics_file=k_file, progress=False)
    assert table.source_format == "image_folder" and len(table) == 17
    assert not table.has_poses and not table.has_depth
    assert table[0].intrinsics == Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)
    assert table.frame_ids == sorted(table.frame_ids)  # capture order (timestamps)
    # without intrinsics SfM estimates them
    assert ingest_scene(rgb, progress=False, max_frames=3)[0].intrinsics is None
    # the parent folder works too: images are found in its rgb/ subfolder
    parent = ingest_scene(rgb.parent, progress=False)
    assert parent.source_format == "image_folder" and parent.frame_ids == table.frame_ids


def test_read_intrinsics_file_forms(tmp_path):
    (tmp_path / "k.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    assert read_intrinsics_file(tmp_path / "k.txt", 640, 480) == Intrinsics(585, 585, 320, 240, 640, 480)
    (tmp_path / "line.txt").write_text("500 501 319.5 239.5 640 480")
    assert read_intrinsics_file(tmp_path / "line.txt") == Intrinsics(500, 501, 319.5, 239.5, 640, 480)
    (tmp_path / "bad.txt").write_text("1 2 3")
    with pytest.raises(InputError, match="bad.txt: cannot read intrinsics"):
        read_intrinsics_file(tmp_path / "bad.txt", 640, 480)


def test_scene_folder_through_its_reader(tmp_path):
    from tagmap.scenes.scene_folder import frame_record, write_cameras_json, write_rgb_png, write_uint16_png

    scene = tmp_path / "scene"
    for d in ("images", "depth", "labels"):
        (scene / d).mkdir(parents=True)
    k = Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48)
    records = []
    for i in range(2):
        fid = f"{i:06d}"
        write_rgb_png(scene / "images" / f"{fid}.png", _rgb(seed=i))
        write_uint16_png(scene / "depth" / f"{fid}.png", np.full((48, 64), 2000, np.uint16))
        write_uint16_png(scene / "labels" / f"{fid}.png", np.ones((48, 64), np.uint16))
        records.append(frame_record(fid, _pose(0.5 * i), k))
    write_cameras_json(scene, records)
    (scene / "instances.json").write_text(
        json.dumps(
            {
                "format": "tagmap-scene-instances",
                "version": 1,
                "instances": [{"id": 1, "class": "fridge", "kind": "object", "room": None, "box": [0, 0, 0, 1, 1, 1]}],
                "rooms": [],
            }
        )
    )
    assert detect_format(scene) == "scene_folder"
    table = ingest_scene(scene, progress=False)
    assert table.source_format == "scene_folder" and table.has_poses and table.has_depth and table.has_labels
    assert table.world_up == [0.0, 0.0, 1.0]
    assert table.instances_path == str(scene / "instances.json")
    assert np.allclose(table[1].T_world_cam, _pose(0.5))
    assert table[0].intrinsics == k


def test_stride_max_frames_and_ignore_poses(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=6)
    t = ingest_scene(scene, stride=2, max_frames=2, ignore_poses=True, progress=False)
    assert t.frame_ids == ["frame-000000", "frame-000002"]
    assert not t.has_poses and t.has_depth


def test_depth_other_size_same_aspect_accepted(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=2, depth_size=(32, 24))
    t = ingest_scene(scene, progress=False)
    assert t.has_depth and t[0].intrinsics.width == 64  # intrinsics stay those of the colour image


def test_world_to_camera_pose_convention(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=2)
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [1, 2, 3]
    np.savetxt(scene / "frame-000001.pose.txt", T)
    t = ingest_scene(scene, pose_convention="world_to_camera", progress=False)
    assert np.allclose(t[1].T_world_cam, np.linalg.inv(T))


def test_orthonormalize_pose_removes_small_drift():
    T = _pose(1.0)
    T[:3, :3] += 3e-4 * np.random.default_rng(0).standard_normal((3, 3))
    assert check_rigid(T) is not None
    fixed = orthonormalize_pose(T)
    assert check_rigid(fixed) is None and np.allclose(fixed[:3, 3], T[:3, 3])
    assert np.abs(fixed[:3, :3] - T[:3, :3]).max() < 2e-3


# --- bad input: one line naming the file and the fix -----------------------------------------


def test_missing_and_empty_folder(tmp_path):
    with pytest.raises(InputError) as e:
        ingest_scene(tmp_path / "nope", progress=False)
    assert "nope: scene folder not found" in _only_message(e)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError) as e:
        ingest_scene(tmp_path / "empty", progress=False)
    assert "empty: scene folder is empty" in _only_message(e)
    (tmp_path / "txt").mkdir()
    (tmp_path / "txt" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="no images"):
        ingest_scene(tmp_path / "txt", progress=False)


def test_truncated_and_garbage_images(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=3)
    Image.fromarray(_rgb(64, 48)).save(scene / "frame-000001.color.png")
    data = (scene / "frame-000001.color.png").read_bytes()
    (scene / "frame-000001.color.png").write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "frame-000001.color.png" in _only_message(e)
    t = ingest_scene(scene, skip_bad_frames=True, progress=False)
    assert t.frame_ids == ["frame-000000", "frame-000002"]
    assert t.dropped[0].frame_id == "frame-000001" and "frame-000001.color.png" in t.dropped[0].reason
    (scene / "frame-000001.color.png").write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="frame-000001.color.png"):
        ingest_scene(scene, progress=False)


def test_depth_wrong_aspect_and_all_zero(tmp_path):
    scene = make_sevenscenes(tmp_path / "a", n=2)
    Image.fromarray(np.full((48, 48), 1000, np.uint16)).save(scene / "frame-000001.depth.png")
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    msg = _only_message(e)
    assert "frame-000001.depth.png" in msg and "aspect ratio" in msg
    scene = make_sevenscenes(tmp_path / "b", n=2)
    Image.fromarray(np.zeros((48, 64), np.uint16)).save(scene / "frame-000000.depth.png")
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "frame-000000.depth.png: depth image is all zeros" in _only_message(e)
    t = ingest_scene(scene, skip_bad_frames=True, progress=False)
    assert t.frame_ids == ["frame-000001"] and "all zeros" in t.dropped[0].reason


def test_depth_cap_makes_all_invalid(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=1)
    with pytest.raises(InputError, match="all zeros"):
        ingest_scene(scene, depth_max_m=1.0, progress=False)  # every depth is 1.5 m


def test_nan_and_non_rigid_pose(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=3)
    T = _pose()
    T[0, 0] = np.nan
    np.savetxt(scene / "frame-000001.pose.txt", T)
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "frame-000001.pose.txt" in _only_message(e) and "NaN" in str(e.value)
    np.savetxt(scene / "frame-000001.pose.txt", np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    assert "frame-000001.pose.txt" in _only_message(e) and "non-rigid" in str(e.value)
    t = ingest_scene(scene, skip_bad_frames=True, progress=False)
    assert t.frame_ids == ["frame-000000", "frame-000002"] and t.dropped[0].path.endswith("frame-000001.pose.txt")


def test_missing_pose_file_among_posed_frames(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=3)
    (scene / "frame-000002.pose.txt").unlink()
    with pytest.raises(InputError, match="frame-000002.pose.txt: no pose"):
        ingest_scene(scene, progress=False)


def test_colmap_model_without_registered_images(tmp_path):
    import pycolmap

    scene = tmp_path / "c"
    (scene / "sparse").mkdir(parents=True)
    (scene / "images").mkdir()
    Image.fromarray(_rgb()).save(scene / "images" / "a.png")
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "PINHOLE", 50.0, 64, 48))
    rec.write_text(str(scene / "sparse"))
    with pytest.raises(InputError) as e:
        ingest_scene(scene, progress=False)
    msg = _only_message(e)
    assert "sparse" in msg and "no registered images" in msg


def test_unknown_format_and_options(tmp_path):
    scene = make_sevenscenes(tmp_path / "s", n=1)
    with pytest.raises(InputError, match="input format 'ply' is unknown"):
        ingest_scene(scene, input_format="ply", progress=False)
    with pytest.raises(InputError, match="pose convention"):
        ingest_scene(scene, pose_convention="sideways", progress=False)


def test_frame_table_rejects_foreign_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="x.json: not a tagmap frame table"):
        read_frame_table(p)
    t = FrameTable(frames=[Frame("a", "/x/a.png")], source_format="image_folder")
    assert FrameTable.from_json(t.to_json()).frames[0].T_world_cam is None


def test_colmap_non_pinhole_camera_is_undistorted(shared_data, tmp_path):
    """A SIMPLE_RADIAL copy of the Maupertuis model: images undistorted to PINHOLE in the cache."""
    import pycolmap

    src = shared_data / "maupertuis_colmap_kapture"
    scene = tmp_path / "radial"
    (scene / "sparse").mkdir(parents=True)
    (scene / "images").symlink_to(src / "images")
    rec = pycolmap.Reconstruction()
    rec.read_text(str(src / "sparse"))
    cam = rec.cameras[1]
    f, cx, cy = cam.params
    radial = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", f, cam.width, cam.height)
    radial.params = [f, cx, cy, 0.02]
    rec.cameras[1] = radial
    rec.write_binary(str(scene / "sparse"))
    cache = tmp_path / "cache"
    table = ingest_scene(scene, undistort_dir=cache, progress=False)
    assert table.extra["undistorted_from"] == ["SIMPLE_RADIAL"]
    assert len(table) == 4 and all(Path(fr.image_path).is_relative_to(cache) for fr in table)
    k = table[0].intrinsics
    assert Image.open(table[0].image_path).size == (k.width, k.height)
    assert k.fx == pytest.approx(k.fy) and abs(k.fx - f) / f < 0.1  # PINHOLE, about the same focal length
    given = ingest_scene(src, progress=False)
    for a, b in zip(table, given):  # undistortion does not move the cameras
        assert np.allclose(a.T_world_cam, b.T_world_cam, atol=1e-9)


def test_image_folder_with_float_metre_depth(tmp_path):
    scene = tmp_path / "s"
    (scene / "images").mkdir(parents=True)
    (scene / "depth").mkdir()
    for i in range(2):
        Image.fromarray(_rgb(seed=i)).save(scene / "images" / f"{i}.png")
        np.save(scene / "depth" / f"{i}.npy", np.full((48, 64), 1.25, np.float32))
    t = ingest_scene(scene, progress=False)
    assert t.has_depth and t.depth_scale == 1.0  # float depth: metres
    t = ingest_scene(scene, depth_scale=0.5, progress=False)
    assert t.depth_scale == 0.5
    (scene / "depth" / "1.npy").unlink()
    with pytest.raises(InputError, match="no depth image for 1.png"):
        ingest_scene(scene, progress=False)
