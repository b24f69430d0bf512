"""World up of a photo-only model, and its horizontal planes (floor, ceiling, tables).

A model without gravity has no up. People hold cameras upright (no roll), so every camera's x
axis is horizontal: up is the direction most perpendicular to all of them (the smallest
eigenvector of their scatter), signed by the cameras' mean up (-y, OpenCV axes). When the x axes
hardly vary (every view looks the same way) that direction is not determined and the mean up,
made perpendicular to the common x axis, is used instead. ``estimate_up`` then refines it with
the dominant plane of the points within ``PLANE_MAX_TILT_DEG`` of it (a floor or table: the
largest horizontal surface a capture sees), which removes the tilt of cameras that look down.

``horizontal_planes`` finds planes perpendicular to up as peaks of the points' heights;
``floor_and_ceiling`` picks the floor (the lowest plane under the cameras with almost no points
below it: a table top has chair legs and cabinets under it) and the ceiling (the same from above).
All lengths here are in model units, thresholds relative to the scene's typical viewing distance.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

PLANE_MAX_TILT_DEG = 30.0  # a plane refines up only when its normal is this close to the cameras' up
PLANE_TOLERANCE = 0.012  # plane thickness (inlier distance) as a fraction of the median viewing distance
RANSAC_ITERATIONS = 600
DEGENERATE_SPREAD = 0.05  # second eigenvalue share of the x-axis scatter below this: yaw hardly varies
MIN_PLANE_POINTS = 15
DOMINANT_PLANE_SHARE = 0.08  # a plane refines up when it holds at least this share of the points
MIN_PLANE_SHARE = 0.01  # a floor or ceiling holds at least this share of the points ...
PLANE_CONTRAST = 4.0  # ... and is this many times denser than the heights beyond it
MAX_SHARE_BEYOND = 0.04  # a floor has at most this share of the points below it (a ceiling: above)
# open space over a floor (under a ceiling), in tolerances: within OPEN_RADIUS horizontally, nothing
# from OPEN_GAP (a floor seen at grazing angles is several tolerances thick) to OPEN_DEPTH away
OPEN_RADIUS, OPEN_GAP, OPEN_DEPTH = 2.0, 6.0, 20.0
# share of a plane's points with open space in front of it: a floor seen at grazing angles meets
# furniture and walls in most places it is textured, the band where walls leave the images has
# wall under (or over) nearly all of its points
MIN_OPEN_SHARE = {+1: 0.2, -1: 0.5}  # floor (open above), ceiling (open below)
FLOOR_MAX_REFIT_DEG = 15.0  # the floor fitted on its own may correct up by at most this


@dataclass(frozen=True)
class Up:
    """World up in model coordinates and how it was found."""

    vector: np.ndarray
    source: str  # "cameras" | "cameras and the dominant plane"
    from_cameras: np.ndarray
    plane_points: int = 0
    refined_by_deg: float = 0.0

    def to_dict(self) -> dict:
        return {
            "vector": [float(v) for v in self.vector],
            "source": self.source,
            "plane_points": int(self.plane_points),
            "refined_by_deg": round(float(self.refined_by_deg), 2),
        }


@dataclass(frozen=True)
class Plane:
    height: float  # along up, model units
    n_points: int
    contrast: float
    thickness: float = 0.0  # robust spread (1.4826 MAD) of its points along up, model units


@dataclass(frozen=True)
class FloorCeiling:
    floor: Plane | None
    ceiling: Plane | None
    tolerance: float  # plane thickness used, model units
    camera_heights: np.ndarray  # along ``axis``, model units
    axis: np.ndarray  # the up the heights are measured along: the floor's own normal when it was fitted


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(_unit(a), _unit(b)), -1.0, 1.0))))


def up_from_cameras(rotations: np.ndarray) -> np.ndarray:
    """Up from camera-to-world rotations (n, 3, 3), OpenCV axes, for upright cameras."""
    R = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    x_axes, mean_up = R[:, :, 0], -R[:, :, 1].mean(axis=0)
    w, v = np.linalg.eigh(x_axes.T @ x_axes / len(R))
    if w[1] < DEGENERATE_SPREAD:  # all x axes nearly parallel: only "perpendicular to x" is known
        common_x = v[:, 2]
        return _unit(mean_up - np.dot(mean_up, common_x) * common_x)
    up = v[:, 0]
    return _unit(up if np.dot(up, mean_up) >= 0 else -up)


def viewing_distance(centres: np.ndarray, points: np.ndarray) -> float:
    """Median distance from a point to its nearest camera centre (the scene's length unit)."""
    from scipy.spatial import cKDTree

    if len(points) == 0 or len(centres) == 0:
        return 1.0
    d, _ = cKDTree(np.asarray(centres, dtype=np.float64)).query(np.asarray(points, dtype=np.float64))
    return float(max(np.median(d), 1e-9))


def dominant_plane(
    points: np.ndarray, near: np.ndarray, max_tilt_deg: float, tolerance: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC plane with its normal within ``max_tilt_deg`` of ``near``: (unit normal, inlier mask)."""
    P = np.asarray(points, dtype=np.float64)
    n = len(P)
    if n < MIN_PLANE_POINTS:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(RANSAC_ITERATIONS, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    normals[ok] /= norms[ok, None]
    cos = normals @ _unit(near)
    ok &= np.abs(cos) >= math.cos(math.radians(max_tilt_deg))
    if not ok.any():
        return None
    normals, a = normals[ok], a[ok]
    offsets = np.einsum("ij,ij->i", normals, a)
    best, best_count = -1, 0
    for start in range(0, len(normals), 100):  # (100, n) distance blocks
        dist = np.abs(P @ normals[start : start + 100].T - offsets[start : start + 100])
        counts = (dist < tolerance).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = start + k, int(counts[k])
    if best < 0 or best_count < MIN_PLANE_POINTS:
        return None
    inliers = np.abs(P @ normals[best] - offsets[best]) < tolerance
    Q = P[inliers]
    for _ in range(2):  # least squares on the inliers, then once more on the refined inliers
        centroid = Q.mean(axis=0)
        normal = np.linalg.svd(Q - centroid, full_matrices=False)[2][2]
        inliers = np.abs((P - centroid) @ normal) < tolerance
        Q = P[inliers]
        if len(Q) < MIN_PLANE_POINTS:
            return None
    if np.dot(normal, near) < 0:
        normal = -normal
    if angle_deg(normal, near) > max_tilt_deg:
        return None
    return normal, inliers


def estimate_up(poses: Mapping[str, np.ndarray] | np.ndarray, points: np.ndarray) -> Up:
    """Up of a model from its camera-to-world poses and points (module docstring)."""
    T = np.stack(list(poses.values())) if isinstance(poses, Mapping) else np.asarray(poses)
    up0 = up_from_cameras(T[:, :3, :3])
    tol = PLANE_TOLERANCE * viewing_distance(T[:, :3, 3], points)
    plane = dominant_plane(points, up0, PLANE_MAX_TILT_DEG, tol)
    if plane is None or plane[1].sum() < max(MIN_PLANE_POINTS, DOMINANT_PLANE_SHARE * len(points)):
        return Up(up0, "cameras", up0)
    normal, inliers = plane
    return Up(normal, "cameras and the dominant plane", up0, int(inliers.sum()), angle_deg(normal, up0))


def edge_plane(heights: np.ndarray, tolerance: float, below: float | None, above: float | None) -> Plane | None:
    """The lowest (``below`` given: under that height) or highest (``above``) plane of ``heights``:
    the first height, scanning from that end, where at least MIN_PLANE_SHARE of the points (and
    MIN_PLANE_POINTS) lie within ``tolerance``, PLANE_CONTRAST times denser than the ten
    tolerances beyond it, with at most MAX_SHARE_BEYOND of all points beyond it. A floor meets
    walls and furniture above it, so only the side away from the scene must be empty."""
    h = np.sort(np.asarray(heights, dtype=np.float64))
    if below is None:  # a ceiling: the same scan on negated heights
        assert above is not None
        found = edge_plane(-h, tolerance, -above, None)
        return None if found is None else Plane(-found.height, found.n_points, found.contrast)
    n = len(h)
    need = max(MIN_PLANE_POINTS, MIN_PLANE_SHARE * n)
    if n < need:
        return None
    step = tolerance / 2
    centres = np.arange(h[0], below, step)
    if not len(centres):
        return None
    inside = np.searchsorted(h, centres + tolerance) - np.searchsorted(h, centres - tolerance)
    beyond_all = np.searchsorted(h, centres - tolerance)
    beyond_near = beyond_all - np.searchsorted(h, centres - 11 * tolerance)
    ok = (inside >= need) & (inside >= PLANE_CONTRAST * beyond_near / 5.0) & (beyond_all <= MAX_SHARE_BEYOND * n)
    hits = np.flatnonzero(ok)
    if not len(hits):
        return None
    first = hits[0]
    window = slice(first, first + 9)  # centre on the plane: the densest height within 4 tolerances
    best = first + int(np.argmax(inside[window]))
    members = h[np.searchsorted(h, centres[best] - tolerance) : np.searchsorted(h, centres[best] + tolerance)]
    contrast = float(inside[best] / max(beyond_near[best] / 5.0, 1.0))
    return Plane(float(np.median(members)), int(inside[best]), contrast)


def open_share(points: np.ndarray, members: np.ndarray, up: np.ndarray, tolerance: float, side: int) -> float:
    """Share of ``points[members]`` with open space on ``side`` (+1 above, -1 below): no point
    within OPEN_RADIUS tolerances horizontally and OPEN_GAP..OPEN_DEPTH tolerances away along up. A
    floor is open above and a ceiling below; the band where walls leave the images is not (the
    wall goes on under it), nor is a shelf with things on it."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    u = _unit(np.asarray(up, dtype=np.float64))
    idx = np.flatnonzero(members)
    if len(idx) == 0:
        return 0.0
    basis = np.linalg.svd(u[None, :])[2][1:]  # two horizontal axes
    flat = P @ basis.T
    heights = P @ u
    tree = cKDTree(flat)
    near = tree.query_ball_point(flat[idx], r=OPEN_RADIUS * tolerance)
    open_count = 0
    for i, neighbours in zip(idx, near, strict=True):
        dh = (heights[np.asarray(neighbours, dtype=np.int64)] - heights[i]) * side
        open_count += not np.any((dh > OPEN_GAP * tolerance) & (dh < OPEN_DEPTH * tolerance))
    return open_count / len(idx)


def fit_plane(
    points: np.ndarray, members: np.ndarray, tolerance: float, near: np.ndarray
) -> tuple[np.ndarray, float, int] | None:
    """Least-squares plane through ``points[members]`` (twice, keeping points within
    ``tolerance``): (unit normal signed like ``near``, offset along it, inliers), or None when too
    few points remain or it tilts more than FLOOR_MAX_REFIT_DEG from ``near``."""
    P = np.asarray(points, dtype=np.float64)
    Q = P[members]
    for _ in range(3):
        if len(Q) < MIN_PLANE_POINTS:
            return None
        centroid = Q.mean(axis=0)
        normal = np.linalg.svd(Q - centroid, full_matrices=False)[2][2]
        keep = members & (np.abs((P - centroid) @ normal) < tolerance)
        Q = P[keep]
    if len(Q) < MIN_PLANE_POINTS:
        return None
    normal = normal if np.dot(normal, near) >= 0 else -normal
    if angle_deg(normal, near) > FLOOR_MAX_REFIT_DEG:
        return None
    return normal, float(Q.mean(axis=0) @ normal), len(Q)


def floor_and_ceiling(
    up: np.ndarray, centres: np.ndarray, points: np.ndarray, under_cameras: bool = True
) -> FloorCeiling:
    """The floor (under every camera) and ceiling (over every camera) of a model along ``up``;
    each must be a surface with open space in front of it (``open_share``), not the edge of what
    the images saw. The floor is then fitted as a plane of its own, and heights (cameras,
    ceiling) are measured along its normal: a model whose up is a few degrees off (a tilted
    table chose it) still gives the cameras' true distance to the floor. ``under_cameras``
    False (an up the input gives): the floor is the lowest plane anywhere, so cameras may be
    under it (a wrong up, mirrored poses)."""
    P = np.asarray(points, dtype=np.float64)
    C = np.asarray(centres, dtype=np.float64)
    axis = _unit(np.asarray(up, dtype=np.float64))
    tol = PLANE_TOLERANCE * viewing_distance(C, P)

    def surface(plane: Plane | None, heights: np.ndarray, side: int) -> Plane | None:
        if plane is None:
            return None
        share = open_share(P, np.abs(heights - plane.height) < tol, axis, tol, side)
        return plane if share >= MIN_OPEN_SHARE[side] else None

    heights = P @ axis
    limit = float((C @ axis).min() - 2 * tol) if under_cameras else float(heights.max(initial=0.0))
    floor = surface(edge_plane(heights, tol, below=limit, above=None), heights, +1)
    if floor is not None:
        # a floor seen at grazing angles is thicker than one tolerance: fit it with two
        fit = fit_plane(P, np.abs(heights - floor.height) < 3 * tol, 2 * tol, axis)
        if fit is not None:
            axis, offset, n_fit = fit
            heights = P @ axis
            band = heights[np.abs(heights - offset) < 2 * tol] - offset
            thickness = float(1.4826 * np.median(np.abs(band - np.median(band)))) if len(band) else 0.0
            floor = Plane(offset, n_fit, floor.contrast, thickness)
    cams = C @ axis
    ceiling = surface(edge_plane(heights, tol, below=None, above=float(cams.max() + 2 * tol)), heights, -1)
    return FloorCeiling(floor, ceiling, tol, cams, axis)


def up_and_floor(poses: Mapping[str, np.ndarray] | np.ndarray, points: np.ndarray) -> tuple[Up, FloorCeiling]:
    """``estimate_up``, then the floor and ceiling along it; up becomes the floor's own normal
    when the floor was fitted (its source then says so)."""
    T = np.stack(list(poses.values())) if isinstance(poses, Mapping) else np.asarray(poses)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    up = estimate_up(T, P)
    planes = floor_and_ceiling(up.vector, T[:, :3, 3], P)
    if planes.floor is not None and not np.allclose(planes.axis, up.vector):
        refined = angle_deg(planes.axis, up.from_cameras)
        up = Up(planes.axis, f"{up.source}, then the floor plane", up.from_cameras, planes.floor.n_points, refined)
    return up, planes
