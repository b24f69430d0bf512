"""The apartment's layout types: rooms on a grid, doors between them, furniture, the apartment itself."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tagmap.scenes.procedural.geometry import (
    CAMERA_HEIGHT_M,
    DOOR_HEIGHT_M,
    DOOR_WIDTH_M,
    WALL_THICKNESS_M,
    Box,
    as_box,
)
from tagmap.scenes.procedural.materials import MaterialTable
from tagmap.scenes.scene_folder import SceneInstance, SceneRoom

GENERATOR_VERSION = 1
MAX_ROOMS = 10

# Room classes in the order rooms are added (RAM tags); repeated classes get "bedroom 2" names.
ROOM_CLASS_ORDER = (
    "living room",
    "kitchen",
    "bedroom",
    "bathroom",
    "office",
    "dining room",
    "hallway",
    "bedroom",
    "bathroom",
    "bedroom",
)


# --- layout -----------------------------------------------------------------------------------


@dataclass
class Room:
    """A room: unique ``name``, tag ``class_name``, interior ``box`` (floor to ceiling)."""

    index: int
    name: str
    class_name: str
    box: Box
    grid_cell: tuple[int, int]
    instance_id: int = 0

    @property
    def centre_xy(self) -> np.ndarray:
        return np.array([(self.box[0] + self.box[3]) / 2, (self.box[1] + self.box[4]) / 2])


@dataclass
class Door:
    """An opening between rooms ``room_a`` and ``room_b`` in the wall between them.

    ``axis`` 0: the wall is perpendicular to x (at x = ``wall_coord``), the opening spans y in
    [``lo``, ``hi``]; ``axis`` 1: the wall is perpendicular to y, the opening spans x.
    """

    room_a: int
    room_b: int
    axis: int
    wall_coord: float
    lo: float
    hi: float
    height: float = DOOR_HEIGHT_M

    @property
    def centre_xy(self) -> np.ndarray:
        mid = (self.lo + self.hi) / 2
        return np.array([self.wall_coord, mid]) if self.axis == 0 else np.array([mid, self.wall_coord])


@dataclass
class Furniture:
    """A furniture instance: class (a RAM tag), room, and its parts (world boxes + materials)."""

    instance_id: int
    class_name: str
    room: str
    parts: list[tuple[Box, int]]

    @property
    def box(self) -> Box:
        b = np.array([p[0] for p in self.parts])
        return as_box((*b[:, :3].min(axis=0), *b[:, 3:].max(axis=0)))


@dataclass
class Apartment:
    """A generated apartment: layout, instances, mesh (triangle instance/material ids), walk."""

    seed: int
    height: float
    rooms: list[Room]
    doors: list[Door]
    furniture: list[Furniture]
    walk_order: list[int]
    walk_xy_yaw: np.ndarray  # (M, 3) dense walk samples: x, y, yaw (rad, heading from +x)
    vertices: np.ndarray
    triangles: np.ndarray
    triangle_instance: np.ndarray
    triangle_material: np.ndarray
    materials: MaterialTable
    lights: np.ndarray  # (L, 3) point lights, one per room under the ceiling
    camera_height: float = CAMERA_HEIGHT_M  # of the walk-through camera above the floor (m)

    def instances(self) -> list[SceneInstance]:
        """Ground-truth instances: one region per room, then the furniture objects."""
        out = [SceneInstance(r.instance_id, r.class_name, "region", r.name, as_box(r.box)) for r in self.rooms]
        out += [
            SceneInstance(f.instance_id, f.class_name, "object", f.room, as_box(round(float(v), 6) for v in f.box))
            for f in self.furniture
        ]
        return sorted(out, key=lambda i: i.id)

    def scene_rooms(self) -> list[SceneRoom]:
        return [SceneRoom(r.name, r.class_name, as_box(r.box)) for r in self.rooms]


def _room_names(classes: Sequence[str]) -> list[str]:
    counts: dict[str, int] = {}
    names = []
    for c in classes:
        counts[c] = counts.get(c, 0) + 1
        names.append(c if counts[c] == 1 else f"{c} {counts[c]}")
    return names


def _grid_cells(n_rooms: int) -> list[tuple[int, int]]:
    """Grid cells (row, col) in snake order: consecutive cells are always adjacent."""
    cols = math.ceil(math.sqrt(n_rooms))
    rows = math.ceil(n_rooms / cols)
    cells = []
    for r in range(rows):
        order = range(cols) if r % 2 == 0 else range(cols - 1, -1, -1)
        for c in order:
            cells.append((r, c))
    return cells[:n_rooms]


def _shared_wall(a: Room, b: Room) -> tuple[int, float, float, float] | None:
    """(axis, wall coordinate, lo, hi) of the wall between adjacent rooms, else None."""
    ax0, ay0, _, ax1, ay1, _ = a.box
    bx0, by0, _, bx1, by1, _ = b.box
    t = WALL_THICKNESS_M + 1e-6
    if abs(bx0 - ax1) <= t or abs(ax0 - bx1) <= t:
        lo, hi = max(ay0, by0), min(ay1, by1)
        coord = (ax1 + bx0) / 2 if abs(bx0 - ax1) <= t else (bx1 + ax0) / 2
        return (0, coord, lo, hi) if hi - lo > DOOR_WIDTH_M + 0.5 else None
    if abs(by0 - ay1) <= t or abs(ay0 - by1) <= t:
        lo, hi = max(ax0, bx0), min(ax1, bx1)
        coord = (ay1 + by0) / 2 if abs(by0 - ay1) <= t else (by1 + ay0) / 2
        return (1, coord, lo, hi) if hi - lo > DOOR_WIDTH_M + 0.5 else None
    return None
