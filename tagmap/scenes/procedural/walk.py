"""The walk-through: orbits inside each room and walks through the doors, and camera poses along it."""

from __future__ import annotations

import math

import numpy as np

from tagmap.scenes.procedural.geometry import MAX_ORBIT_M, MIN_ORBIT_SWEEP_RAD, WALL_CLEARANCE_M
from tagmap.scenes.procedural.layout import Apartment, Door, Room

# --- walk -------------------------------------------------------------------------------------


def _orbit_axes(room: Room, max_orbit_m: float = MAX_ORBIT_M) -> tuple[float, float]:
    x0, y0, _, x1, y1, _ = room.box
    half_x, half_y = (x1 - x0) / 2 - WALL_CLEARANCE_M, (y1 - y0) / 2 - WALL_CLEARANCE_M
    return (float(np.clip(half_x, 0.35, max_orbit_m)), float(np.clip(half_y, 0.35, max_orbit_m)))


def _walk(
    rooms: list[Room], order: list[int], doors_between: dict[tuple[int, int], Door], max_orbit_m: float = MAX_ORBIT_M
) -> np.ndarray:
    """Dense walk samples (x, y, yaw): in every room an inward-looking orbit (an ellipse around
    the centre, camera looking at the centre), joined by straight walks through the doors.

    The orbit of a room starts where the entry door's ray from the centre meets the ellipse and
    ends opposite the exit door, so the camera looks where it walks at both joins. It takes the
    shorter way round unless that is under a quarter turn; the first and last rooms get half a
    turn, a single room a full turn. ``max_orbit_m`` caps the ellipse's semi-axes (the camera
    always keeps ``WALL_CLEARANCE_M`` from the walls).
    """
    samples: list[np.ndarray] = []

    def orbit_point(room: Room, phi: float) -> np.ndarray:
        ax, ay = _orbit_axes(room, max_orbit_m)
        return room.centre_xy + np.array([ax * math.cos(phi), ay * math.sin(phi)])

    def line(p: np.ndarray, q: np.ndarray, yaw_p: float, yaw_q: float) -> None:
        n = max(2, int(np.linalg.norm(q - p) / 0.02) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        xy = p + s * (q - p)
        dyaw = (yaw_q - yaw_p + math.pi) % (2 * math.pi) - math.pi
        yaw = yaw_p + s[:, 0] * dyaw
        samples.append(np.column_stack([xy, yaw]))

    def ray_angle(room: Room, target_xy: np.ndarray) -> float:
        v = target_xy - room.centre_xy
        return math.atan2(v[1], v[0])

    prev_end: tuple[np.ndarray, float] | None = None
    for k, ri in enumerate(order):
        room = rooms[ri]
        entry = doors_between[(order[k - 1], ri)] if k > 0 else None
        exit_ = doors_between[(ri, order[k + 1])] if k + 1 < len(order) else None
        phi_exit = ray_angle(room, exit_.centre_xy) + math.pi if exit_ is not None else None
        if entry is not None:
            phi_start = ray_angle(room, entry.centre_xy)
        elif phi_exit is not None:
            phi_start = phi_exit - math.pi  # first room: half a turn, ending opposite the exit
        else:
            phi_start = 0.0
        if phi_exit is None:
            sweep = math.pi if entry is not None else 2 * math.pi  # last room: half a turn
        else:
            ccw = (phi_exit - phi_start) % (2 * math.pi)
            sweep = ccw if ccw <= math.pi else ccw - 2 * math.pi  # the shorter way round ...
            if abs(sweep) < MIN_ORBIT_SWEEP_RAD:  # ... unless it would hardly look around
                sweep = sweep - math.copysign(2 * math.pi, sweep) if sweep != 0 else 2 * math.pi
        start_xy = orbit_point(room, phi_start)
        if entry is not None and prev_end is not None:
            door_xy = entry.centre_xy
            to_door = door_xy - prev_end[0]
            into_room = start_xy - door_xy
            yaw_out = math.atan2(to_door[1], to_door[0])
            yaw_in = math.atan2(into_room[1], into_room[0])
            mid = yaw_out + ((yaw_in - yaw_out + math.pi) % (2 * math.pi) - math.pi) / 2
            line(prev_end[0], door_xy, prev_end[1], mid)
            line(door_xy, start_xy, mid, yaw_in)
        n = max(8, int(abs(sweep) / math.radians(0.5)))
        phis = phi_start + np.linspace(0.0, sweep, n)
        ax, ay = _orbit_axes(room, max_orbit_m)
        xy = room.centre_xy + np.column_stack([ax * np.cos(phis), ay * np.sin(phis)])
        look = room.centre_xy - xy
        yaw = np.arctan2(look[:, 1], look[:, 0])
        samples.append(np.column_stack([xy, yaw]))
        end_xy = xy[-1]
        if exit_ is not None:
            walk_dir = exit_.centre_xy - end_xy
            prev_end = (end_xy, math.atan2(walk_dir[1], walk_dir[0]))
            # Turn from the inward look to the walking direction on the spot is avoided: the
            # orbit ends opposite the exit, where both directions agree.
            samples.append(np.column_stack([end_xy[None], [[math.atan2(walk_dir[1], walk_dir[0])]]]))
        else:
            prev_end = (end_xy, float(yaw[-1]))
    walk = np.concatenate(samples)
    walk[:, 2] = np.unwrap(walk[:, 2])
    return walk


def camera_pose(x: float, y: float, z: float, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at (x, y, z) looking along ``yaw`` (from +x, about +z)
    tilted by ``pitch`` (negative looks down), with no roll."""
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, (x, y, z)
    return T


def walkthrough_poses(
    apartment: Apartment, n_frames: int, metres_per_radian: float = 0.6, camera_height: float | None = None
) -> np.ndarray:
    """``n_frames`` camera-to-world poses spaced evenly along the walk, where a metre of walking
    counts as much as ``1/metres_per_radian`` radians of turning (so both overlap between frames);
    the camera bobs slightly (about ``camera_height``, default the apartment's) and looks 8-22 degrees down."""
    walk = apartment.walk_xy_yaw
    step = np.hypot(np.diff(walk[:, 0]), np.diff(walk[:, 1])) + metres_per_radian * np.abs(np.diff(walk[:, 2]))
    cost = np.concatenate([[0.0], np.cumsum(step)])
    targets = np.linspace(0.0, cost[-1], n_frames) if n_frames > 1 else np.array([0.0])
    x = np.interp(targets, cost, walk[:, 0])
    y = np.interp(targets, cost, walk[:, 1])
    yaw = np.interp(targets, cost, walk[:, 2])
    phase = targets / max(cost[-1], 1e-9) * 2 * math.pi * max(1.0, n_frames / 14.0)
    pitch = np.radians(-15.0 + 7.0 * np.sin(phase))
    z = (apartment.camera_height if camera_height is None else camera_height) + 0.04 * np.sin(1.7 * phase)
    return np.stack([camera_pose(*args) for args in zip(x, y, z, yaw, pitch)])
