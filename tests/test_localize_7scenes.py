"""Real geometry: localization on 7-Scenes redkitchen (ground-truth camera-to-world poses, Kinect
depth in millimetres, K = 585/320/240).

30 3D points are made by back-projecting valid depth pixels. Each point gets its own tag in
exactly the viewpoints whose frustum holds it (near 0.2 m <= depth <= far, far = the frame's 80th
depth percentile, projection inside the image) and whose sensor depth at the projection agrees
within 10 cm (it is visible, not occluded). The highest-vote proposal must lie within 0.5 m of its
point (point-to-box distance) for at least 90 % of the points. A control that gives each point
the viewpoints of the point farthest from it must fail that bar, so the check measures
localization and not box size.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from viewpoint_helpers import viewpoint_table

from tagmap.localization import LocalizationOptions, localize_all
from tagmap.tag_map import TagMap
from tagmap.viewpoints import ViewpointTable

PAPER = LocalizationOptions.preset("paper")  # the assertions below are the paper algorithm's

FX = FY = 585.0
CX, CY, W, H = 320.0, 240.0, 640, 480
NEAR = 0.2
N_POINTS = 30


@pytest.fixture(scope="module")
def kitchen(sevenscenes):
    frames = sevenscenes / "frames"
    ids = sorted(p.name[: len("frame-000000")] for p in frames.glob("frame-*.pose.txt"))[::2]  # 100 frames
    assert len(ids) >= 90
    T = np.stack([np.loadtxt(frames / f"{i}.pose.txt") for i in ids])
    depth = np.stack([np.asarray(Image.open(frames / f"{i}.depth.png"), dtype=np.float32) / 1000.0 for i in ids])
    depth[depth >= 65.0] = 0.0  # 65535 = invalid in some Kinect exports
    far = np.array([np.percentile(d[d > 0], 80) for d in depth])
    vt = viewpoint_table(
        T, fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H, near=NEAR, far=far, ids=ids,
        image_path=[f"frames/{i}.color.jpg" for i in ids],
        depth_mean=[d[d > 0].mean() for d in depth], depth_median=[np.median(d[d > 0]) for d in depth],
    )  # fmt: skip
    return vt, depth


def sample_points(vt: ViewpointTable, depth: np.ndarray, n_points: int, seed: int = 0) -> np.ndarray:
    """World points back-projected from random valid depth pixels inside their frame's far plane."""
    rng = np.random.default_rng(seed)
    points = []
    while len(points) < n_points:
        f, u, v = int(rng.integers(len(vt))), int(rng.integers(W)), int(rng.integers(H))
        z = float(depth[f, v, u])
        if not (NEAR < z <= vt.far_m[f]):
            continue
        x_cam = np.array([(u + 0.5 - CX) / FX * z, (v + 0.5 - CY) / FY * z, z])
        points.append(vt.T_world_cam[f, :3, :3] @ x_cam + vt.T_world_cam[f, :3, 3])
    return np.array(points)


def seeing_viewpoints(vt: ViewpointTable, depth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n_views, n_points) bool: in the frustum and the sensor depth agrees within 10 cm."""
    R, t = vt.T_world_cam[:, :3, :3], vt.T_world_cam[:, :3, 3]
    cam = np.einsum("vji,vpj->vpi", R, points[None] - t[:, None])
    z = cam[..., 2]
    zs = np.where(z > 0, z, 1.0)
    u, v = FX * cam[..., 0] / zs + CX, FY * cam[..., 1] / zs + CY
    inside = (z >= NEAR) & (z <= vt.far_m[:, None]) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
    ui = np.clip(np.floor(u).astype(int), 0, W - 1)
    vi = np.clip(np.floor(v).astype(int), 0, H - 1)
    sensor = depth[np.arange(len(vt))[:, None], vi, ui]
    return inside & (sensor > 0) & (np.abs(sensor - z) <= 0.10)


def top_box_distances(vt: ViewpointTable, sees: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: distance to its tag's highest-vote box (inf without one), and box diagonals."""
    views, pts = np.nonzero(sees)
    tm = TagMap(vt, [f"point{p:02d}" for p in pts], vt.viewpoint_id[views])
    top = {r["tag"]: r for r in localize_all(tm, PAPER).to_pylist() if r["proposal_id"].endswith("#0")}
    dist, diag = np.full(len(points), np.inf), np.full(len(points), np.nan)
    for p in range(len(points)):
        r = top.get(f"point{p:02d}")
        if r is None:
            continue
        lo = np.array([r["xmin"], r["ymin"], r["zmin"]])
        hi = np.array([r["xmax"], r["ymax"], r["zmax"]])
        dist[p] = np.linalg.norm(np.maximum(0.0, np.maximum(lo - points[p], points[p] - hi)))
        diag[p] = np.linalg.norm(hi - lo)
    return dist, diag


def test_highest_vote_proposal_is_near_the_point(kitchen):
    vt, depth = kitchen
    points = sample_points(vt, depth, N_POINTS)
    sees = seeing_viewpoints(vt, depth, points)
    assert np.all(sees.sum(0) >= 1)  # the source frame sees its own point
    dist, diag = top_box_distances(vt, sees, points)
    within = dist <= 0.5
    print(
        f"7-Scenes: {within.mean():.0%} of {N_POINTS} points within 0.5 m of their top box; "
        f"median views {np.median(sees.sum(0)):.0f}, median box diagonal {np.nanmedian(diag):.2f} m"
    )
    assert within.mean() >= 0.9
    assert np.nanmedian(diag) < 3.0  # boxes are local, not the whole kitchen

    # control: each point given the viewpoints of the point farthest from it fails the bar
    farthest = np.linalg.norm(points[:, None] - points[None], axis=2).argmax(1)
    dist_wrong, _ = top_box_distances(vt, sees[:, farthest], points)
    print(f"control: {(dist_wrong <= 0.5).mean():.0%} within 0.5 m")
    assert (dist_wrong <= 0.5).mean() < 0.5
