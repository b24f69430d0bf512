"""Procedural apartments and the label-carrying scene folder (docs/scene-format.md).

One 4-room apartment is rendered once per session (24 frames, 320x240) and shared by the tests
that check geometry (depth, poses, labels) against the generator's ground truth.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tagmap.cli import main as cli_main
from tagmap.errors import InputError
from tagmap.scenes import procedural, scene_folder
from tagmap.scenes.procedural import catalogue, generate_apartment, geometry, layout, render_walkthrough
from tagmap.scenes.scene_folder import load_depth_m, load_image, load_labels, read_scene_folder

SEED = 3
N_FRAMES = 24


@pytest.fixture(scope="module")
def apartment():
    return generate_apartment(seed=SEED, n_rooms=4)


@pytest.fixture(scope="module")
def scene_dir(apartment, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scene") / "apartment"
    render_walkthrough(apartment, out, n_frames=N_FRAMES, width=320, height=240, progress=False)
    return out


@pytest.fixture(scope="module")
def scene(scene_dir):
    return read_scene_folder(scene_dir, require_instances=True)


def _backproject(depth_m: np.ndarray, frame) -> tuple[np.ndarray, np.ndarray]:
    """World points of the valid depth pixels (COLMAP pixel centres at i + 0.5) and their (v, u)."""
    K = frame.intrinsics
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    x = (u + 0.5 - K.cx) / K.fx * z
    y = (v + 0.5 - K.cy) / K.fy * z
    cam = np.stack([x, y, z, np.ones_like(z)], axis=1)
    return (cam @ frame.T_world_cam.T)[:, :3], np.stack([v, u], axis=1)


def _project(points: np.ndarray, T_world_cam: np.ndarray, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cam = (np.c_[points, np.ones(len(points))] @ np.linalg.inv(T_world_cam).T)[:, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * cam[:, 0] / z + K.cx
        v = K.fy * cam[:, 1] / z + K.cy
    return u, v, z


# --- generator ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n_rooms", [1, 4, 10])
def test_layout_is_consistent(n_rooms):
    apt = generate_apartment(seed=11, n_rooms=n_rooms)
    assert len(apt.rooms) == n_rooms
    names = [r.name for r in apt.rooms]
    assert len(set(names)) == n_rooms
    assert all(r.class_name in procedural.ROOM_FURNITURE for r in apt.rooms)
    # Rooms do not overlap; consecutive rooms of the walk share a door.
    for i, a in enumerate(apt.rooms):
        for b in apt.rooms[i + 1 :]:
            assert not geometry._boxes_overlap(a.box, b.box)
    pairs = {frozenset((d.room_a, d.room_b)) for d in apt.doors}
    for a, b in zip(apt.walk_order[:-1], apt.walk_order[1:]):
        assert frozenset((a, b)) in pairs
    # Furniture stays inside its room; different instances' parts do not interpenetrate.
    room_box = {r.name: r.box for r in apt.rooms}
    for item in apt.furniture:
        rb, fb = room_box[item.room], item.box
        assert all(fb[k] >= rb[k] - 1e-6 for k in range(3)) and all(fb[k] <= rb[k] + 1e-6 for k in range(3, 6)), item
    for i, a in enumerate(apt.furniture):
        for b in apt.furniture[i + 1 :]:
            for pa, _ in a.parts:
                for pb, _ in b.parts:
                    assert not geometry._boxes_overlap(pa, pb, margin=-1e-6), (a.class_name, b.class_name)
    # The walk never passes through furniture taller than the camera's knees-to-head range.
    xy = apt.walk_xy_yaw[:, :2]
    for item in apt.furniture:
        if item.box[5] > 1.2:
            assert not np.any(geometry._inside_xy(item.box, xy, 0.1)), item.class_name
    # Every walk sample is inside a room (or in a door opening between two).
    inside = np.zeros(len(xy), dtype=bool)
    for r in apt.rooms:
        inside |= geometry._inside_xy(r.box, xy, geometry.WALL_THICKNESS_M / 2 + 1e-6)
    assert inside.all()


def test_room_surfaces_face_the_room():
    apt = generate_apartment(seed=5, n_rooms=4)
    v, t = apt.vertices, apt.triangles
    centroid = v[t].mean(axis=1)
    normal = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    for room in apt.rooms:
        b = np.asarray(room.box)
        mine = (apt.triangle_instance == room.instance_id) & np.all(
            (centroid >= b[:3] - 1e-6) & (centroid <= b[3:] + 1e-6), axis=1
        )
        centre = (b[:3] + b[3:]) / 2
        assert mine.sum() >= 12  # floor, ceiling, 4 walls (2 triangles each) at least
        assert np.all(np.einsum("ij,ij->i", normal[mine], centre - centroid[mine]) > 0)


def test_classes_are_ram_tags(shared_data):
    vocabulary = set((shared_data / "ram-vocabulary" / "ram_tag_list.txt").read_text(encoding="utf-8").splitlines())
    classes = {s.class_name for specs in procedural.ROOM_FURNITURE.values() for s in specs}
    classes |= {c.class_name for specs in procedural.ROOM_FURNITURE.values() for s in specs for c in s.on_top}
    classes |= {catalogue.CHAIR.class_name, catalogue.WINDOW.class_name}
    classes |= set(layout.ROOM_CLASS_ORDER)
    assert classes - vocabulary == set()


def test_bad_room_count():
    with pytest.raises(InputError, match="1 to 10 rooms"):
        generate_apartment(n_rooms=0)
    with pytest.raises(InputError, match="1 to 10 rooms"):
        generate_apartment(n_rooms=11)


# --- rendering ----------------------------------------------------------------------------------


def test_same_seed_gives_identical_bytes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        render_walkthrough(
            generate_apartment(seed=7, n_rooms=2), out, n_frames=4, width=160, height=120, progress=False
        )
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert {"instances.json", "cameras.json", "mesh.ply", "scene.json"} <= {str(f) for f in files}
    assert len([f for f in files if f.parts[0] == "images"]) == 4
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    other = generate_apartment(seed=8, n_rooms=2)
    assert json.dumps([i.to_json() for i in other.instances()]) != (a / "instances.json").read_text()


def test_depth_reprojects_between_frames(scene):
    """Back-projected depth of one frame lands, through the poses, on the depth another frame
    measures: this fails for a wrong pose convention (world-to-camera, OpenGL axes) or pixel
    convention."""
    agree_fractions, wrong_fractions = [], []
    for i in range(0, N_FRAMES - 1, 2):
        fi, fj = scene.frames[i], scene.frames[i + 1]
        di, dj = load_depth_m(fi, scene.depth_scale), load_depth_m(fj, scene.depth_scale)
        points, _ = _backproject(di, fi)
        K = fj.intrinsics
        u, v, z = _project(points, fj.T_world_cam, K)
        ok = (z > 0.1) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        if ok.mean() < 0.3:
            continue  # little overlap (e.g. walking through a door)
        measured = dj[v[ok].astype(int), u[ok].astype(int)]
        agree_fractions.append(np.mean(np.abs(measured - z[ok]) < 0.01))
        # The same test with the pose read as world-to-camera fails.
        wrong_u, wrong_v, wrong_z = _project(points, np.linalg.inv(fj.T_world_cam), K)
        wrong_ok = (wrong_z > 0.1) & (wrong_u >= 0) & (wrong_u < K.width) & (wrong_v >= 0) & (wrong_v < K.height)
        wrong = dj[wrong_v[wrong_ok].astype(int), wrong_u[wrong_ok].astype(int)]
        wrong_fractions.append(np.sum(np.abs(wrong - wrong_z[wrong_ok]) < 0.01) / max(1, wrong_ok.size))
    assert len(agree_fractions) >= (N_FRAMES // 2) // 2, "consecutive frames should mostly overlap"
    assert max(wrong_fractions) < 0.05
    # Occlusion and depth edges (nearest-pixel lookup) account for the rest.
    assert np.median(agree_fractions) > 0.8, agree_fractions


def test_depth_lies_on_the_mesh(scene, apartment):
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(
        o3d.core.Tensor(apartment.vertices.astype(np.float32)), o3d.core.Tensor(apartment.triangles.astype(np.uint32))
    )
    frame = scene.frames[5]
    points, _ = _backproject(load_depth_m(frame, scene.depth_scale), frame)
    dist = rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert np.percentile(dist, 99) < 0.002  # mm rounding of depth
    assert len(points) > 0.99 * frame.intrinsics.width * frame.intrinsics.height  # closed rooms: every ray hits


def test_labels_lie_in_their_instance_boxes(scene):
    boxes = {inst.id: np.asarray(inst.box) for inst in scene.instances}
    tol = geometry.WALL_THICKNESS_M / 2 + 0.01  # door jambs/thresholds reach into the wall
    inside_fraction = []
    for frame in scene.frames[::3]:
        depth = load_depth_m(frame, scene.depth_scale)
        labels = load_labels(frame)
        assert labels.dtype == np.uint16
        points, vu = _backproject(depth, frame)
        ids = labels[vu[:, 0], vu[:, 1]]
        assert set(np.unique(ids)) <= set(boxes) | {0}
        lo = np.stack([boxes[i][:3] for i in ids]) - tol
        hi = np.stack([boxes[i][3:] for i in ids]) + tol
        inside_fraction.append(np.all((points >= lo) & (points <= hi), axis=1).mean())
    assert min(inside_fraction) > 0.999, inside_fraction


def test_every_room_is_seen_and_most_objects(scene, apartment):
    seen = set()
    for frame in scene.frames:
        seen |= set(np.unique(load_labels(frame)).tolist())
    for room in apartment.rooms:
        assert room.instance_id in seen, room.name
    objects = [i for i in scene.instances if i.kind == "object"]
    assert np.mean([o.id in seen for o in objects]) > 0.6


def test_instances_follow_the_format(scene, apartment):
    regions = [i for i in scene.instances if i.kind == "region"]
    assert sorted(r.class_name for r in regions) == sorted(r.class_name for r in apartment.rooms)
    assert {r.room for r in regions} == {r.name for r in scene.rooms}
    for inst in scene.instances:
        if inst.kind == "object":
            room = scene.room_by_name(inst.room)
            assert all(inst.box[k] >= room.box[k] - 1e-6 for k in range(3))
    for room, r in zip(scene.rooms, apartment.rooms):
        assert room.name == r.name and room.class_name == r.class_name


def test_sift_finds_many_features(scene):
    import pycolmap

    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = 1
    extractor = pycolmap.FeatureExtractor.create(options, device=pycolmap.Device.cpu)
    counts = []
    for frame in (scene.frames[0], scene.frames[N_FRAMES // 2], scene.frames[-1]):
        gray = np.asarray(Image.fromarray(load_image(frame)).convert("L"))
        keypoints, _ = extractor.extract_from_uint8_array(np.ascontiguousarray(gray))
        counts.append(len(np.asarray(keypoints)))
    assert min(counts) > 250, counts


def test_scene_folder_round_trip(scene_dir, scene, apartment):
    cameras = json.loads((scene_dir / "cameras.json").read_text())
    assert cameras["format"] == "tagmap-scene" and cameras["version"] == 1
    assert cameras["depth_scale"] == 1000.0 and cameras["world_up"] == [0.0, 0.0, 1.0]
    assert len(scene.frames) == N_FRAMES
    assert [f.frame_id for f in scene.frames] == [f"{i:06d}" for i in range(N_FRAMES)]
    expected = procedural.walkthrough_poses(apartment, N_FRAMES)
    np.testing.assert_allclose(scene.poses, expected, atol=1e-12)
    # Camera at about 1.5 m, +z up, OpenCV axes: the camera's y axis (down) points down.
    assert np.all(np.abs(scene.poses[:, 2, 3] - 1.5) < 0.1)
    assert np.all(scene.poses[:, 2, 1] < -0.9)
    K = scene.frames[0].intrinsics
    assert (K.width, K.height, K.cx, K.cy) == (320, 240, 160.0, 120.0)
    assert scene.instances == apartment.instances()
    assert scene.mesh_path is not None and scene.params["seed"] == SEED
    rgb = load_image(scene.frames[0])
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8 and rgb.std() > 20
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(scene.mesh_path))
    assert len(mesh.triangles) == len(apartment.triangles) and mesh.has_vertex_colors()


# --- bad scene folders ----------------------------------------------------------------------------


def _corrupt_copy(scene_dir: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(scene_dir, copy)
    return copy


def _edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize(
    "case, file, message",
    [
        ("no_cameras", "cameras.json", "missing"),
        ("bad_json", "cameras.json", "not valid JSON"),
        ("wrong_format", "cameras.json", "tagmap-scene"),
        ("newer_version", "cameras.json", "newer"),
        ("non_rigid", "cameras.json", "non-rigid"),
        ("nan_pose", "cameras.json", "finite"),
        ("no_frames", "cameras.json", "non-empty"),
        ("missing_image", "images/000002.png", "missing"),
        ("missing_intrinsics", "cameras.json", "intrinsics"),
        ("duplicate_frame", "cameras.json", "duplicate frame_id"),
        ("duplicate_id", "instances.json", "duplicate instance id"),
        ("bad_kind", "instances.json", '"object" or "region"'),
        ("bad_box", "instances.json", "min above its max"),
        ("unknown_room", "instances.json", 'not in "rooms"'),
    ],
)
def test_bad_scene_folder_names_the_file(scene_dir, tmp_path, case, file, message):
    copy = _corrupt_copy(scene_dir, tmp_path)
    cams, insts = copy / "cameras.json", copy / "instances.json"
    if case == "no_cameras":
        cams.unlink()
    elif case == "bad_json":
        cams.write_text(cams.read_text()[:-20])
    elif case == "wrong_format":
        _edit_json(cams, lambda d: d.update(format="something-else"))
    elif case == "newer_version":
        _edit_json(cams, lambda d: d.update(version=2))
    elif case == "non_rigid":
        _edit_json(
            cams, lambda d: d["frames"][1].update(T_world_cam=[2.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1])
        )
    elif case == "nan_pose":
        _edit_json(cams, lambda d: d["frames"][1]["T_world_cam"].__setitem__(3, float("nan")))
    elif case == "no_frames":
        _edit_json(cams, lambda d: d.update(frames=[]))
    elif case == "missing_image":
        (copy / "images" / "000002.png").unlink()
    elif case == "missing_intrinsics":
        _edit_json(cams, lambda d: d["frames"][0].pop("fx"))
    elif case == "duplicate_frame":
        _edit_json(cams, lambda d: d["frames"][1].update(frame_id=d["frames"][0]["frame_id"]))
    elif case == "duplicate_id":
        _edit_json(insts, lambda d: d["instances"][1].update(id=d["instances"][0]["id"]))
    elif case == "bad_kind":
        _edit_json(insts, lambda d: d["instances"][0].update(kind="furniture"))
    elif case == "bad_box":
        _edit_json(insts, lambda d: d["instances"][0].update(box=[1, 1, 1, 0, 0, 0]))
    elif case == "unknown_room":
        _edit_json(insts, lambda d: d["instances"][-1].update(room="attic"))
    with pytest.raises(InputError) as info:
        read_scene_folder(copy, require_instances=True)
    text = str(info.value)
    assert str(copy / file) in text and message in text and "\n" not in text


def test_depth_of_wrong_size_is_refused(scene_dir, tmp_path):
    copy = _corrupt_copy(scene_dir, tmp_path)
    Image.fromarray(np.zeros((10, 10), dtype=np.uint16)).save(copy / "depth" / "000001.png")
    scene = read_scene_folder(copy)
    with pytest.raises(InputError, match="000001.png: size 10x10 differs"):
        load_depth_m(scene.frames[1], scene.depth_scale)


# --- writing: atomic output and the CLI ---------------------------------------------------------------


def test_crash_leaves_nothing_and_replace_is_atomic(tmp_path, monkeypatch):
    apt = generate_apartment(seed=1, n_rooms=1)
    out = tmp_path / "scene"
    render_walkthrough(apt, out, n_frames=2, width=64, height=48, progress=False)
    before = (out / "cameras.json").read_bytes()
    calls = {"n": 0}
    real = scene_folder.write_rgb_png  # what write_rendered_view calls for every view

    def failing(path, array):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full")
        real(path, array)

    monkeypatch.setattr(scene_folder, "write_rgb_png", failing)
    with pytest.raises(OSError, match="disk full"):
        render_walkthrough(apt, out, n_frames=3, width=64, height=48, progress=False)
    assert (out / "cameras.json").read_bytes() == before  # the old scene is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no temporary folder left
    monkeypatch.setattr(scene_folder, "write_rgb_png", real)
    render_walkthrough(apt, out, n_frames=3, width=64, height=48, progress=False)
    assert len(read_scene_folder(out).frames) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_cli_generate_scene(tmp_path, capsys):
    out = tmp_path / "cli_scene"
    assert (
        cli_main(
            [
                "generate-scene",
                str(out),
                "--seed",
                "2",
                "--rooms",
                "2",
                "--frames",
                "3",
                "--width",
                "64",
                "--height",
                "48",
                "--quiet",
            ]
        )
        == 0
    )
    scene = read_scene_folder(out, require_instances=True)
    assert len(scene.frames) == 3 and len(scene.rooms) == 2
    assert scene.params["seed"] == 2
    assert cli_main(["generate-scene", str(tmp_path / "x"), "--rooms", "12", "--quiet"]) == 2
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert cli_main(["generate-scene", str(busy), "--frames", "2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "1 to 10 rooms" in err and f"{busy}: folder is not empty" in err
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt"]


# --- SfM on a generated walk-through ----------------------------------------------------------------


def _register_fraction(scene_dir: Path, work: Path, known_intrinsics: bool) -> float:
    """Share of frames pycolmap registers (SIFT, sequential matching, incremental mapping).

    ``known_intrinsics``: a PINHOLE camera fixed to the scene's intrinsics (what a scene folder
    provides); else a SIMPLE_RADIAL camera whose focal length SfM estimates.
    """
    import pycolmap

    db = work / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    reader = pycolmap.ImageReaderOptions()
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1
    options.random_seed = 0
    if known_intrinsics:
        K = read_scene_folder(scene_dir).frames[0].intrinsics
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{K.fx},{K.fy},{K.cx},{K.cy}"
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
    pycolmap.extract_features(
        db,
        scene_dir / "images",
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 8
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(db, scene_dir / "images", work / "sparse", options=options)
    best = max((m.num_reg_images() for m in models.values()), default=0)
    return best / len(list((scene_dir / "images").glob("*.png")))


def test_sfm_registers_a_short_walkthrough(tmp_path):
    """Two rooms, 30 frames through the door, focal length unknown to SfM: pycolmap registers
    at least 90 % (measured: all)."""
    out = tmp_path / "sfm_scene"
    render_walkthrough(generate_apartment(seed=0, n_rooms=2), out, n_frames=30, width=320, height=240, progress=False)
    assert _register_fraction(out, tmp_path, known_intrinsics=False) >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize(
    "seed, n_rooms, n_frames, known_intrinsics",
    [
        (0, 4, 60, False),
        (1, 4, 60, False),
        (7, 6, 120, True),
        (5, 10, 200, True),
    ],
)
def test_sfm_registers_the_default_walkthrough(tmp_path, seed, n_rooms, n_frames, known_intrinsics):
    """15 frames per room for 4 rooms, 20 beyond. Beyond 4 rooms SfM needs the scene's
    intrinsics: with the focal length free, 6 rooms / 90 frames registered only 47 (seed 7) in
    the largest model; with them 71-90 of 90 (varies between runs), hence 120 frames here."""
    out = tmp_path / "sfm_scene"
    render_walkthrough(generate_apartment(seed=seed, n_rooms=n_rooms), out, n_frames=n_frames, progress=False)
    assert _register_fraction(out, tmp_path, known_intrinsics) >= 0.9


def test_vary_heights_draws_camera_and_door_heights_per_seed_and_keeps_the_layout():
    from tagmap.scenes.procedural import generate_apartment, walkthrough_poses

    heights = []
    for seed in range(6):
        fixed = generate_apartment(seed=seed, n_rooms=3)
        varied = generate_apartment(seed=seed, n_rooms=3, vary_heights=True)
        assert fixed.camera_height == 1.5 and {d.height for d in fixed.doors} == {2.1}
        assert 1.1 <= varied.camera_height <= 1.8 and all(1.95 <= d.height <= 2.2 for d in varied.doors)
        assert [f.box for f in varied.furniture] == [f.box for f in fixed.furniture]  # same layout
        assert [(d.lo, d.hi) for d in varied.doors] == [(d.lo, d.hi) for d in fixed.doors]
        z = walkthrough_poses(varied, 20)[:, 2, 3]
        assert abs(np.median(z) - varied.camera_height) < 0.05
        heights.append(varied.camera_height)
    assert len(set(heights)) == 6 and max(heights) - min(heights) > 0.2
