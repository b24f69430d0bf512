"""Keyframes (issue 18 part 1): the frames that add views, by pose change and view overlap, on
cases with answers known by hand, on 7-Scenes, and through the pipeline."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tagmap.keyframes import (
    FrameView,
    KeyframeRule,
    depth_samples,
    names_sort_as_video,
    rotation_angle_deg,
    seen_fraction,
    select_keyframes,
    sequence_kind,
)
from tagmap.viewpoints import Intrinsics, look_at

K = Intrinsics(100.0, 100.0, 80.0, 60.0, 160, 120)  # 77 degrees wide
WALL_DEPTH_M = 2.0


def _wall_view(fid: str, x: float = 0.0, yaw_deg: float = 0.0, depth: float = WALL_DEPTH_M) -> FrameView:
    """A camera at (x, 0, 1) looking along +y (turned by ``yaw_deg`` about z) at the wall y = depth."""
    yaw = math.radians(yaw_deg)
    forward = (math.sin(yaw), math.cos(yaw), 0.0)
    T = look_at((x, 0.0, 1.0), forward)
    # depth image of the plane y = depth seen from this camera (z-depth per pixel)
    h, w = 30, 40
    k = K.scaled(w, h)
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu)], axis=-1) @ T[:3, :3].T
    t = (depth - T[1, 3]) / rays[..., 1]
    z = np.where(t > 0, t, 0.0)  # the ray parameter of a unit-z camera ray is its z-depth
    return FrameView(fid, T, K, depth=z.astype(np.float32))


def test_a_still_camera_gives_one_keyframe_and_the_rest_fully_covered():
    views = [_wall_view(f"f{i}") for i in range(6)]
    sel = select_keyframes(views)
    assert sel.keyframe_ids == ["f0"]
    assert sel.covered_by[1:] == ["f0"] * 5
    assert np.allclose(sel.overlap[1:], 1.0)
    assert sel.reasons() == {"first": 1}


def test_translation_beyond_the_limit_makes_a_keyframe():
    # 0.1 m steps sideways in front of a wall: a frame up to 0.3 m from a keyframe is covered
    # (0.3 m of a 3.2 m wide view: 91 % overlap), the next one is too far from it
    views = [_wall_view(f"f{i}", x=0.1 * i) for i in range(10)]
    sel = select_keyframes(views, KeyframeRule(max_translation_m=0.3, max_rotation_deg=20, min_overlap=0.8))
    assert sel.keyframe_ids == ["f0", "f4", "f8"]
    assert sel.reason[4] == "translation"
    assert sel.covered_by[1:4] == ["f0"] * 3 and sel.covered_by[5:8] == ["f4"] * 3


def test_view_overlap_decides_when_the_camera_turns():
    # turning in place by 5 degrees: a keyframe turned by a sees the image columns whose ray
    # angle t has |t + a| within its half field of view atan(0.8) = 38.7 deg, i.e. a share
    # (tan(38.7 - a) + 0.8) / 1.6 of them: 0.84 at 10 degrees, 0.77 at 15 (< 0.8): a keyframe
    # every 15 degrees, made by the overlap rule before the 25-degree rotation limit
    views = [_wall_view(f"f{i}", yaw_deg=5.0 * i) for i in range(9)]
    sel = select_keyframes(views, KeyframeRule(max_translation_m=0.3, max_rotation_deg=25, min_overlap=0.8))
    assert sel.keyframe_ids == ["f0", "f3", "f6"]
    assert sel.reason[3] == "overlap" and sel.reason[6] == "overlap"
    assert sel.overlap[2] == pytest.approx(0.84, abs=0.02)  # 10 degrees: covered by f0
    assert sel.overlap[3] == pytest.approx(0.77, abs=0.03)
    # a looser overlap rule leaves it to the rotation limit
    loose = select_keyframes(views, KeyframeRule(max_translation_m=0.3, max_rotation_deg=25, min_overlap=0.5))
    assert loose.keyframe_ids == ["f0", "f6"] and loose.reason[6] == "rotation"


def test_what_the_keyframe_saw_behind_or_in_front_is_not_covered():
    key = _wall_view("key", depth=2.0)
    # the same pose, but now something stands 0.5 m in front of the wall the keyframe saw
    nearer = _wall_view("nearer", depth=1.5)
    T = nearer.T_world_cam
    world = nearer.camera_points() @ T[:3, :3].T + T[:3, 3]
    assert seen_fraction(world, key) == 0.0
    # within 10 % of the depth it agrees (sensor noise)
    close = _wall_view("close", depth=2.1)
    world = close.camera_points() @ T[:3, :3].T + T[:3, 3]
    assert seen_fraction(world, key) == 1.0
    sel = select_keyframes([key, nearer])
    assert sel.keyframe_ids == ["key", "nearer"] and sel.overlap[1] == 0.0


def test_a_revisit_is_covered_by_the_first_keyframe_not_only_the_last():
    xs = [0.0, 0.4, 0.8, 1.2, 0.8, 0.4, 0.0]  # out along the wall and back
    views = [_wall_view(f"f{i}", x=x) for i, x in enumerate(xs)]
    sel = select_keyframes(views)
    assert sel.keyframe_ids == ["f0", "f1", "f2", "f3"]
    assert sel.covered_by[4:] == ["f2", "f1", "f0"]


def test_frames_without_depth_are_judged_by_the_pose_change():
    views = [FrameView(f"f{i}", look_at((0.1 * i, 0, 1), (0, 1, 0)), K) for i in range(8)]
    sel = select_keyframes(views)  # 0.3 m
    assert sel.keyframe_ids == ["f0", "f4"]
    assert all(math.isnan(o) for o in sel.overlap)
    # SfM points (camera frame) stand in for depth
    pts = np.array([[x, y, 2.0] for x in np.linspace(-1.5, 1.5, 7) for y in (-1.0, 0.0, 1.0)])
    with_points = [FrameView(v.frame_id, v.T_world_cam, K, points=pts) for v in views]
    assert 0.5 < select_keyframes(with_points).overlap[1] <= 1.0


def test_rotation_angle_and_depth_grid():
    a = look_at((0, 0, 0), (0, 1, 0))
    b = look_at((0, 0, 0), (math.sin(0.3), math.cos(0.3), 0))
    assert rotation_angle_deg(a[:3, :3], b[:3, :3]) == pytest.approx(math.degrees(0.3))
    d = np.arange(48, dtype=np.float32).reshape(6, 8)
    g = depth_samples(d, (4, 3))
    assert g.shape == (3, 4) and g[0, 0] == d[1, 1] and g[2, 3] == d[5, 7]


@pytest.mark.parametrize(
    "names, video",
    [
        (["frame_00001.jpg", "frame_00002.jpg", "frame_00003.jpg"], True),
        (["frame-000000.color.jpg", "frame-000005.color.jpg", "frame-000010.color.jpg"], True),  # every 5th
        (["00.png", "01.png", "02.png", "03.png"], True),
        (["IMG_1201.JPG", "IMG_1202.JPG", "IMG_1205.JPG"], False),  # gaps: a photo set
        (["a.jpg", "b.jpg", "c.jpg"], False),
        (["x_1.jpg", "y_2.jpg", "x_3.jpg"], False),
        (["f1.jpg", "f2.jpg"], False),  # too few to say
        (["f3.jpg", "f2.jpg", "f1.jpg"], False),
    ],
)
def test_names_that_sort_as_a_video(names, video):
    assert names_sort_as_video(names) is video


def test_sequence_kind_by_reader_and_names():
    from tagmap.frames import Frame, FrameTable

    def table(fmt, names, **extra):
        return FrameTable([Frame(n, f"/s/{n}") for n in names], source_format=fmt, extra=extra)

    assert sequence_kind(table("7scenes", ["a.jpg", "b.jpg"]))[0] is True
    assert sequence_kind(table("image_folder", ["IMG_3.jpg", "IMG_9.jpg", "IMG_1.jpg"]))[0] is False
    assert sequence_kind(table("image_folder", ["f_001.png", "f_002.png", "f_003.png"]))[0] is True
    assert sequence_kind(table("colmap", ["f_001.png", "f_002.png", "f_003.png"], sequence=False))[0] is False


def test_sevenscenes_keyframes_cover_every_dropped_frame(sevenscenes):
    from tagmap.depth import load_depth_m
    from tagmap.readers.sevenscenes import read_pose_file

    k = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
    frames = sorted((sevenscenes / "frames").glob("frame-*.pose.txt"))[:60]
    views = []
    for p in frames:
        fid = p.name.split(".")[0]
        depth = depth_samples(load_depth_m(p.with_name(f"{fid}.depth.png"), 1000.0))
        views.append(FrameView(fid, read_pose_file(p), k, depth=depth))
    rule = KeyframeRule()
    sel = select_keyframes(views, rule)
    # 60 frames at 6 Hz (3.5 cm, 2.4 degrees apart): a keyframe every few frames
    assert 8 <= sel.n_keyframes <= 30, sel.n_keyframes
    by_id = {v.frame_id: v for v in views}
    for d in sel.dropped():
        f, key = by_id[d["frame_id"]], by_id[d["covered_by"]]
        assert np.linalg.norm(f.T_world_cam[:3, 3] - key.T_world_cam[:3, 3]) <= rule.max_translation_m
        assert rotation_angle_deg(f.T_world_cam, key.T_world_cam) <= rule.max_rotation_deg
        assert d["overlap"] >= rule.min_overlap
    # greedy and deterministic
    assert select_keyframes(views, rule).keyframe_ids == sel.keyframe_ids


def test_the_pipeline_keeps_only_keyframes_and_says_so(sevenscenes, tmp_path):
    """A dense 7-Scenes stretch (20 consecutive frames): viewpoints.parquet holds only the
    keyframes, the manifest counts the dropped frames, the pose graph has a node per kept
    keyframe; --keyframes false keeps every frame."""
    from pipeline_helpers import sevenscenes_subset

    from tagmap.driver import build_map
    from tagmap.mapdir.artifacts import load_map, read_manifest, read_pose_graph
    from tagmap.stages.options import BuildOptions

    scene = sevenscenes_subset(sevenscenes, tmp_path / "dense", every=1, count=20)
    out = build_map(scene, tmp_path / "out", BuildOptions.from_flat(tagger_threads=1))
    manifest = read_manifest(out / "manifest.json")
    kf = manifest["keyframes"]
    assert kf["enabled"] is True and kf["why"].startswith("auto: 7scenes")
    assert kf["n_frames"] == 20 and 2 <= kf["n_keyframes"] < 15 and kf["n_dropped"] == 20 - kf["n_keyframes"]
    assert kf["min_overlap"] == 0.8 and kf["max_translation_m"] == 0.3 and kf["max_rotation_deg"] == 20.0
    vps = load_map(out).viewpoints
    record = json.loads(next((out / "stages").glob("keyframes-*/keyframes.json")).read_text())
    assert list(vps.viewpoint_id) == record["keyframe_ids"]
    nodes, _ = read_pose_graph(out)
    assert nodes.num_rows == int(vps.kept.sum())
    # off: every frame, and the thresholds do not enter the hash
    off = build_map(scene, tmp_path / "off", BuildOptions.from_flat(keyframes="false", tagger_threads=1))
    assert len(load_map(off).viewpoints) == 20
    assert read_manifest(off / "manifest.json")["keyframes"] == {
        "enabled": False,
        "why": "--keyframes false",
        "n_frames": 20,
        "n_keyframes": 20,
        "n_dropped": 0,
    }
