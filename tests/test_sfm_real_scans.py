"""SfM on real scans without depth (issue 22): scale estimated from the geometry, checked geometry,
shared cameras, the same poses on every run. Real data from ../shared/data, small and downscaled
(<= 30 frames, <= 640 px); printed figures (-s) go to the closing notes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tagmap.errors import TagmapError
from tagmap.ingest import ingest_scene
from tagmap.sfm import run_sfm, similarity_align
from tagmap.sfm.cues import ScaleRefusal, estimate_scale
from tagmap.sfm.sanity import geometry_report
from tagmap.stages.options import PosesOptions


def _gt_scale_error(result, gt_poses) -> float:
    ids = sorted(result.poses)
    s, _, _ = similarity_align(
        np.array([result.poses[i][:3, 3] for i in ids]), np.array([gt_poses[i][:3, 3] for i in ids])
    )
    return 1.0 / s - 1.0


def test_sevenscenes_colour_frames_get_a_metric_scale_without_depth(sevenscenes, tmp_path):
    """40 colour frames came out 5.4x too large with --assume-metric and refused without it."""
    full = ingest_scene(sevenscenes, stride=8, progress=False)  # 25 frames over the whole trajectory
    gt = {f.frame_id: f.T_world_cam for f in full}
    frames = full.with_frames([replace(f, T_world_cam=None, depth_path=None) for f in full])
    result = run_sfm(frames, tmp_path, PosesOptions(sfm_max_image_size=640), progress=False)
    err = _gt_scale_error(result, gt)
    m = result.metric.to_dict()
    print(f"\n7-Scenes colour only: {result.n_registered}/25, scale {m['value']:.4f} (error {100 * err:+.1f} %), {m}")
    assert result.scale_source == "prior" and m["source"] == "prior" and m["cues"][0]["cue"] == "camera_height"
    assert abs(err) <= 0.15 and 0.05 < m["uncertainty"] < 0.2
    assert result.metric.describe().endswith("from camera height; override with --scale")
    assert m["estimate"]["up"]["source"].startswith("cameras")


def test_generated_apartment_with_a_known_camera_height(tmp_path):
    """A robot's --camera-height-m: the floor fit alone then sets the scale (true height drawn per seed)."""
    from tagmap.scenes.procedural import generate_apartment, render_walkthrough

    apt = generate_apartment(seed=11, n_rooms=1, vary_heights=True)
    assert 1.1 <= apt.camera_height <= 1.8 and apt.camera_height != 1.5
    scene = render_walkthrough(apt, tmp_path / "apt", n_frames=24, width=320, height=240, progress=False)
    full = ingest_scene(scene, progress=False)
    gt = {f.frame_id: f.T_world_cam for f in full}
    assert np.median([T[2, 3] for T in gt.values()]) == pytest.approx(apt.camera_height, abs=0.05)
    frames = full.with_frames([replace(f, T_world_cam=None, depth_path=None, labels_path=None) for f in full])
    options = PosesOptions(sfm_max_image_size=320, camera_height_m=apt.camera_height)
    result = run_sfm(frames, tmp_path / "sfm", options, progress=False)
    err = _gt_scale_error(result, gt)
    print(f"\napartment seed 11 (camera {apt.camera_height} m given): scale error {100 * err:+.1f} %")
    assert abs(err) < 0.08 and 0.03 / apt.camera_height <= result.metric.uncertainty < 0.08


def test_maupertuis_aerial_model_refuses_to_guess(shared_data, tmp_path):
    from tagmap.stages.poses import run_poses

    frames = ingest_scene(shared_data / "maupertuis_colmap_kapture", progress=False)
    with pytest.raises(ScaleRefusal) as e:
        run_poses(frames, tmp_path, PosesOptions(), log=lambda m: None)
    msg = str(e.value)
    assert "look mostly down" in msg and "--scale" in msg and "--assume-metric" in msg and "\n" not in msg
    assert not (tmp_path / "poses.parquet").exists()
    record = run_poses(frames, tmp_path, PosesOptions(assume_metric=True), log=lambda m: None)
    assert record["metric_scale"]["source"] == "assumed" and record["geometry"]["errors"] == []
    with pytest.raises(TagmapError, match="m across.*--max-scene-extent-m"):  # 1 unit = 1 km: no indoor scene
        run_poses(frames, tmp_path / "km", PosesOptions(scale=1000.0), log=lambda m: None)


def test_sacre_coeur_outdoor_photos_refuse_and_keep_their_cameras(shared_data, tmp_path):
    frames = ingest_scene(shared_data / "sacre_coeur_hloc" / "mapping", progress=False)
    result = run_sfm(frames, tmp_path, PosesOptions(assume_metric=True, sfm_max_image_size=640), progress=False)
    assert result.n_registered >= 8 and result.options["n_cameras"] >= 8  # internet photos: their own cameras
    with pytest.raises(ScaleRefusal) as e:
        estimate_scale(result.poses, result.points_xyz, "sacre_coeur")
    print(f"\nSacre Coeur: {e.value}")
    assert "--scale" in str(e.value) and "--assume-metric" in str(e.value)


def test_nyu_frames_share_one_camera(shared_data, tmp_path):
    """NYU's PNG frames (no EXIF) each got a camera of their own: focal lengths 1195-12974 px, true 518."""
    from tagmap.sfm.extract import camera_groups

    color = shared_data / "nyu_dining_room_slambook2" / "color"
    names = sorted(p.name for p in color.iterdir())
    assert camera_groups(color, names) == [names]
    frames = ingest_scene(color, progress=False)
    result = run_sfm(frames, tmp_path, PosesOptions(assume_metric=True, sfm_max_image_size=640), progress=False)
    focals = sorted(result.focal_lengths.values())
    print(f"\nNYU: {result.n_registered}/5, {result.options['n_cameras']} camera(s), focal {focals}")
    assert result.options["n_cameras"] == 1 and np.ptp(focals) == 0.0
    assert 0.25 * 640 < focals[0] < 4.0 * 640  # inside the focal bounds


def test_focal_spread_within_one_camera_fails_naming_the_fix():
    focals = {f"{i}": f for i, f in enumerate([1195.0, 2400.0, 12974.0, 5000.0, 1800.0])}
    report = geometry_report(
        "/data/nyu", n_frames=5, centres=np.zeros((5, 3)), focals=focals, camera_groups=[list(focals)]
    )
    assert report["focal_spread"] == pytest.approx(12974 / 1195, rel=1e-3)
    msg = report["errors"][0]
    assert msg.startswith("/data/nyu: SfM gave one camera focal lengths of 1195-12974 px (10.9x")
    assert "--intrinsics-file" in msg and "--sfm-camera-mode single" in msg
    # two physical cameras (two groups) may differ: no error
    ok = geometry_report(
        "x", n_frames=2, centres=np.zeros((2, 3)), focals={"a": 500.0, "b": 1500.0}, camera_groups=[["a"], ["b"]]
    )
    assert ok["errors"] == [] and ok["focal_spread"] == 1.0
    borderline = geometry_report(
        "x", n_frames=10, centres=np.zeros((6, 3)), focals={"a": 500.0, "b": 800.0}, camera_groups=[["a", "b"]]
    )
    assert borderline["errors"] == [] and len(borderline["warnings"]) == 2  # 6 of 10 posed, spread 1.6x


def test_extent_and_cameras_under_the_floor_fail():
    far = np.array([[0.0, 0.0, 1.5], [150.0, 0.0, 1.5]])
    report = geometry_report("/data/s", n_frames=2, centres=far)
    assert "m across (over --max-scene-extent-m 100)" in report["errors"][0] and "--scale" in report["errors"][0]
    assert geometry_report("/data/s", n_frames=2, centres=far, metric=False)["errors"] == []  # --assume-metric
    assert geometry_report("/data/s", n_frames=2, centres=far, max_scene_extent_m=500)["errors"] == []
    under = geometry_report(
        "/d",
        n_frames=4,
        centres=np.zeros((4, 3)),
        camera_to_floor_m=np.array([-1.4, -1.3, -1.5, 1.4]),
        floor_known_up=True,
    )
    assert "3 of 4 cameras are under the floor" in under["errors"][0] and "--up" in under["errors"][0]
    flipped = geometry_report("/d", n_frames=4, centres=np.zeros((4, 3)), cameras_up_deg=175.0)
    assert "upside down" in flipped["errors"][0]
    low = geometry_report("/d", n_frames=4, centres=np.zeros((4, 3)), camera_to_floor_m=np.full(4, 0.1))
    assert low["errors"] == [] and "0.10 m above the floor" in low["warnings"][0]


def test_same_images_and_seed_give_the_same_poses(shared_data, tmp_path):
    """Four runs of the same photos gave scale errors of +443.5 .. +461.4 %: image ids followed the
    extraction threads' finishing order and geometric verification was unseeded."""
    import pycolmap

    frames = ingest_scene(shared_data / "tum_fr3_office_superglue" / "rgb", progress=False)[:12]
    runs = []
    for k in range(2):
        work = tmp_path / f"run{k}"
        result = run_sfm(frames, work, PosesOptions(assume_metric=True, sfm_max_image_size=320), progress=False)
        db = pycolmap.Database.open(str(work / "database.db"))
        ids = {im.name: im.image_id for im in db.read_all_images()}
        db.close()
        assert [ids[n] for n in sorted(ids)] == list(range(1, len(ids) + 1))  # ids in name order
        runs.append(result)
    a, b = runs
    assert set(a.poses) == set(b.poses) and all(np.array_equal(a.poses[i], b.poses[i]) for i in a.poses)
    assert np.array_equal(a.points_xyz, b.points_xyz) and a.options["mapper_threads"] == 1
