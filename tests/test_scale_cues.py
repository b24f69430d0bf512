"""Metric scale without depth (issue 22 item 1): world up, floor and ceiling, the cues, refusals.

Constructed rooms have answers known by hand: a model in units of 0.25 m (so metres per unit =
0.25) whose cameras stand 1.40 m above the floor must come out at 0.25; real SfM runs check the
same on 7-Scenes colour frames, a generated apartment, Maupertuis and Sacre Coeur.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tagmap.sfm.cues import ScaleRefusal, check_object_sizes, combine, estimate_scale, load_priors
from tagmap.sfm.gravity import estimate_up, floor_and_ceiling, up_from_cameras

UNIT_M = 0.25  # metres per model unit of the constructed models


def _camera(centre, yaw, pitch, roll=0.0):
    """Camera-to-world (OpenCV axes) in a z-up world, looking along yaw, tilted by pitch and roll."""
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, centre
    return T


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def room(
    seed=0,
    camera_height=1.40,
    ceiling=None,
    floor=True,
    n_floor=300,
    table=True,
    pitch_deg=-20.0,
    n_cameras=20,
    far_points=0,
):
    """A 5 x 4 m room in metres, z up: floor, walls, a table top at 0.74 m with legs and chairs
    under it (the table holds more points than the floor), cameras around the room's middle.
    Returned rotated and shifted into an arbitrary frame and divided by UNIT_M (model units)."""
    rng = np.random.default_rng(seed)
    pts = []
    if floor:
        pts.append(
            np.column_stack([rng.uniform(0, 5, n_floor), rng.uniform(0, 4, n_floor), rng.normal(0, 0.005, n_floor)])
        )
    low = 0.05 if floor else 0.6  # walls up to 2.0 m (the images end there), down to the floor when it is seen
    for x in (0.0, 5.0):
        n = 250
        pts.append(np.column_stack([np.full(n, x), rng.uniform(0, 4, n), rng.uniform(low, 2.0, n)]))
    for y in (0.0, 4.0):
        n = 250
        pts.append(np.column_stack([rng.uniform(0, 5, n), np.full(n, y), rng.uniform(low, 2.0, n)]))
    if table:
        n = 700
        pts.append(np.column_stack([rng.uniform(1.5, 3.5, n), rng.uniform(1.5, 2.5, n), rng.normal(0.74, 0.005, n)]))
        for lx, ly in ((1.55, 1.55), (3.45, 1.55), (1.55, 2.45), (3.45, 2.45)):  # legs and chairs under it
            n = 40
            pts.append(np.column_stack([rng.normal(lx, 0.02, n), rng.normal(ly, 0.02, n), rng.uniform(0.02, 0.72, n)]))
        pts.append(np.column_stack([rng.uniform(1.0, 4.0, 80), rng.uniform(1.0, 3.0, 80), rng.uniform(0.1, 0.45, 80)]))
    if ceiling is not None:
        n = 200
        pts.append(np.column_stack([rng.uniform(0, 5, n), rng.uniform(0, 4, n), rng.normal(ceiling, 0.005, n)]))
    if far_points:
        pts.append(
            np.column_stack(
                [rng.uniform(-80, 80, far_points), rng.uniform(60, 90, far_points), rng.uniform(0, 30, far_points)]
            )
        )
    P = np.concatenate(pts)
    cams = []
    for k in range(n_cameras):
        phi = 2 * math.pi * k / n_cameras
        centre = np.array([2.5 + 1.0 * math.cos(phi), 2.0 + 0.8 * math.sin(phi), camera_height + rng.normal(0, 0.03)])
        yaw = phi + math.pi + rng.normal(0, 0.3)
        cams.append(_camera(centre, yaw, math.radians(pitch_deg + rng.normal(0, 5)), math.radians(rng.normal(0, 2))))
    R, t = _rotation([0.3, -1.0, 0.5], 1.1), np.array([3.0, -1.0, 7.0])
    P_model = (P @ R.T + t) / UNIT_M
    poses = []
    for T in cams:
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R @ T[:3, :3], (R @ T[:3, 3] + t) / UNIT_M
        poses.append(M)
    return np.stack(poses), P_model, R @ np.array([0.0, 0.0, 1.0])


def _angle(a, b):
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


# --- constructed cases ------------------------------------------------------------------------------------------
def test_priors_are_data_with_sources():
    priors = load_priors()
    assert {"camera_height", "floor_to_ceiling", "door_height", "table_height"} <= set(priors)
    for p in priors.values():
        assert p.typical_m > 0 and 0 < p.spread_m < p.typical_m and p.use in ("scale", "check") and len(p.source) > 20
    assert priors["camera_height"].use == "scale" and priors["door_height"].tags == ("door",)


def test_up_from_upright_cameras_ignores_their_pitch():
    rng = np.random.default_rng(4)  # views over half a turn, looking 35 degrees down, 2 degrees of roll
    poses = np.stack(
        [_camera(np.zeros(3), y, math.radians(-35), math.radians(rng.normal(0, 2))) for y in np.linspace(0, 3, 12)]
    )
    up = np.array([0.0, 0.0, 1.0])
    assert _angle(up_from_cameras(poses[:, :3, :3]), up) < 2.0
    mean_up = -poses[:, :3, 1].mean(axis=0)  # the cameras' mean up leans with their pitch
    assert _angle(mean_up, up) > 15.0


def test_floor_is_not_the_table_and_scale_is_recovered():
    poses, points, up = room()
    est = estimate_scale(poses, points, "room")
    assert est.scale == pytest.approx(UNIT_M, rel=0.03)
    assert [c.name for c in est.cues] == ["camera_height"] and est.uncertainty == pytest.approx(0.15 / 1.40, rel=0.01)
    assert _angle(est.up.vector, up) < 1.0 and "floor plane" in est.up.source
    assert est.to_dict()["camera_height_m"] == pytest.approx(1.40, abs=0.05)
    assert est.describe().startswith(f"{est.scale:.4g} +/- 11 % from camera height")


def test_ceiling_adds_a_cue_and_narrows_the_uncertainty():
    poses, points, _ = room(ceiling=2.55, camera_height=1.25)
    est = estimate_scale(poses, points, "room")
    assert [c.name for c in est.cues] == ["camera_height", "floor_to_ceiling"]
    ceiling_cue = est.cues[1]
    assert ceiling_cue.scale == pytest.approx(UNIT_M, rel=0.02)
    assert est.uncertainty < 0.07  # both cues: 1 / sqrt(1/0.107^2 + 1/0.078^2) = 0.063
    # camera at 1.25 m alone says 0.25 * 1.40 / 1.25 = 0.28; the ceiling pulls the estimate towards 0.25
    assert UNIT_M < est.scale < UNIT_M * 1.40 / 1.25


def test_given_camera_height_for_robots():
    poses, points, _ = room(camera_height=0.6)
    est = estimate_scale(poses, points, "robot", camera_height_m=0.6)
    assert est.scale == pytest.approx(UNIT_M, rel=0.03) and est.uncertainty == pytest.approx(0.05, rel=0.05)
    assert "given (--camera-height-m)" in est.notes[0]


def test_only_a_table_in_view_refuses_naming_the_fixes():
    poses, points, _ = room(floor=False)
    with pytest.raises(ScaleRefusal) as e:
        estimate_scale(poses, points, "/data/closeup")
    msg = str(e.value)
    assert msg.startswith("/data/closeup: no floor found") and "--scale" in msg and "--assume-metric" in msg
    assert "\n" not in msg


def test_aerial_views_refuse():
    poses, points, _ = room(pitch_deg=-75.0)
    with pytest.raises(ScaleRefusal, match="look mostly down.*--scale.*--assume-metric"):
        estimate_scale(poses, points, "aerial")


def test_cues_that_disagree_refuse():
    poses, points, _ = room(ceiling=6.0)  # a hall: 1.40 m cameras, a 6 m ceiling
    with pytest.raises(ScaleRefusal, match="cues disagree.*camera height.*floor-to-ceiling"):
        estimate_scale(poses, points, "hall")


def test_outdoor_extent_refuses():
    poses, points, _ = room(far_points=3000)
    with pytest.raises(ScaleRefusal, match="m across: an outdoor set.*--assume-metric"):
        estimate_scale(poses, points, "square")


def test_combine_weights_by_inverse_variance():
    from tagmap.sfm.cues import Cue

    a, b = Cue("camera_height", 1.0, 1.0, 0.1), Cue("floor_to_ceiling", 1.0, 2.0, 0.1)  # scales 1 and 2
    s, sigma, worst = combine([a, b])
    w_a, w_b = 1 / 0.1**2, 1 / 0.05**2
    assert math.log(s) == pytest.approx(w_b * math.log(2) / (w_a + w_b))
    assert sigma == pytest.approx(1 / math.sqrt(w_a + w_b))
    assert worst == pytest.approx(math.log(2) / math.sqrt(0.1**2 + 0.05**2))


def test_floor_under_the_cameras_when_up_is_given():
    """With an up the input gives, the floor is the lowest plane anywhere, so cameras can be under it."""
    poses, points, up = room()
    fc = floor_and_ceiling(up, poses[:, :3, 3], points, under_cameras=False)
    assert (fc.camera_heights - fc.floor.height > 0).all()
    under = poses.copy()
    under[:, :3, 3] -= 2 * 1.40 / UNIT_M * up  # the cameras mirrored through the floor
    fc = floor_and_ceiling(up, under[:, :3, 3], points, under_cameras=False)
    assert fc.floor is not None and (fc.camera_heights - fc.floor.height < 0).all()


def test_estimate_up_keeps_cameras_when_no_plane_dominates():
    poses, points, up = room(floor=False, table=False)
    est = estimate_up(poses, points)
    assert est.source == "cameras" and _angle(est.vector, up) < 3.0


def test_object_sizes_only_check():
    import pyarrow as pa

    def table(rows):
        cols = {
            k: [r[k] for r in rows]
            for k in ("tag", "proposal_id", "votes", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
        }
        return pa.table(cols)

    door = {
        "tag": "door",
        "proposal_id": "door#0",
        "votes": 9,
        "xmin": 0,
        "ymin": 0,
        "zmin": 0,
        "xmax": 1,
        "ymax": 0.2,
        "zmax": 2.2,
    }
    small = {**door, "proposal_id": "door#1", "votes": 2, "zmax": 9.0}  # not the top proposal: ignored
    desk = {
        "tag": "desk",
        "proposal_id": "desk#0",
        "votes": 5,
        "xmin": 0,
        "ymin": 0,
        "zmin": 0,
        "xmax": 1,
        "ymax": 1,
        "zmax": 0.9,
    }
    from tagmap.sfm.cues import CHECK_BOX_INFLATION as k

    ok = check_object_sizes(table([door, small, desk]), [0, 0, 1])
    assert ok["warning"] is None and [o["tag"] for o in ok["objects"]] == ["door", "desk"]
    assert ok["ratio"] == pytest.approx(math.sqrt((2.2 / 2.03) * (0.9 / 0.74)) / k, rel=1e-3)
    huge = check_object_sizes(table([{**door, "zmax": 16.0}, {**desk, "zmax": 7.0}]), [0, 0, 1])
    assert "4.3x what the metric scale leads to expect" in huge["warning"] and "--scale" in huge["warning"]
    small_map = check_object_sizes(table([{**door, "zmax": 0.5}, {**desk, "zmax": 0.2}]), [0, 0, 1])
    assert small_map["ratio"] < 0.2 and small_map["warning"]
    assert check_object_sizes(table([door]), None)["objects"] == []  # no up: nothing to measure along
    json.dumps(huge)


def test_cameras_at_very_different_heights_refuse():
    """Sacre Coeur's photos came from all over the hill: its 'floor' was under cameras 0.05-3.2x apart."""
    poses, points, up = room()
    poses = poses.copy()
    poses[::2, :3, 3] += (3.0 / UNIT_M) * up  # every other camera 3 m higher
    with pytest.raises(ScaleRefusal, match="very different heights above the lowest surface seen.*--assume-metric"):
        estimate_scale(poses, points, "hill")
