"""Procedural apartments with ground truth, rendered along a walk-through into a scene folder.

The repository cannot ship third-party images, so the demo, the pipeline tests and the
evaluation run on scenes generated here, deterministically from a seed:

- ``generate_apartment(seed, n_rooms)`` lays out 1..10 named rooms on a grid (``kitchen``,
  ``living room``, ``bedroom``, ...: RAM tags), joins rooms by doors (a walk order visits every
  room through doors), places furniture whose class names are RAM tags (``fridge``, ``couch``,
  ``bed``, ``toilet bowl``, ...) and builds one triangle mesh with an instance id and a material
  per triangle. Room structure (floor, walls, jambs, ceiling) is one ``region`` instance per
  room; furniture instances are ``object`` instances.
- ``render_walkthrough(apartment, out_dir, n_frames, ...)`` raycasts the mesh with open3d's
  ``RaycastingScene`` along a smooth walk (camera at about 1.5 m, orbiting each room looking
  inwards, then walking through the door to the next room) into RGB, depth (uint16 mm) and
  per-pixel instance ids, and writes the label-carrying scene folder (docs/scene-format.md).

Textures are evaluated at the 3D hit point of each ray (world-anchored: the same surface point
has the same colour from every view), from multi-octave value noise mixed with planks, tiles,
spots and stripes, times view-independent Lambert shading from one light per room. That gives
SIFT hundreds of repeatable features per frame, so pycolmap SfM registers the frames.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from tagmap.atomic import replace_dir
from tagmap.raycast import raycasting_scene
from tagmap.errors import InputError
from tagmap.scenes.scene_folder import (
    CAMERAS_FILE,
    MESH_FILE,
    SCENE_PARAMS_FILE,
    SceneInstance,
    SceneRoom,
    frame_record,
    write_cameras_json,
    write_instances_json,
    write_rgb_png,
    write_uint16_png,
)
from tagmap.viewpoints import Intrinsics

GENERATOR_VERSION = 1
MAX_ROOMS = 10
WALL_THICKNESS_M = 0.1
DOOR_WIDTH_M = 0.9
DOOR_HEIGHT_M = 2.1
CAMERA_HEIGHT_M = 1.5
WALL_CLEARANCE_M = 0.9  # the orbit keeps the camera this far from the walls
MAX_ORBIT_M = 0.7  # semi-axes of the look-around orbit (small: overlap between frames)
MIN_ORBIT_SWEEP_RAD = math.pi / 2  # an orbit shorter than this goes the long way round instead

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

Box = tuple[float, float, float, float, float, float]


# --- materials --------------------------------------------------------------------------------

PATTERN_NOISE, PATTERN_PLANKS, PATTERN_TILES, PATTERN_SPOTS, PATTERN_STRIPES = range(5)

# palette name -> (pattern, base colours to choose from, contrast colour scale, noise frequency /m, pattern scale m)
PALETTES: dict[str, tuple[int, Sequence[tuple[float, float, float]], float, float, float]] = {
    "wood_floor": (PATTERN_PLANKS, [(0.55, 0.38, 0.22), (0.68, 0.50, 0.32), (0.45, 0.30, 0.18)], 0.45, 2.0, 0.16),
    "tile_floor": (PATTERN_TILES, [(0.78, 0.78, 0.74), (0.62, 0.66, 0.70), (0.70, 0.62, 0.55)], 0.40, 3.0, 0.30),
    "carpet": (PATTERN_NOISE, [(0.50, 0.42, 0.40), (0.40, 0.45, 0.52), (0.52, 0.50, 0.38)], 0.65, 7.0, 0.0),
    "wallpaper_spots": (PATTERN_SPOTS, [(0.86, 0.82, 0.72), (0.78, 0.84, 0.86), (0.88, 0.80, 0.80)], 0.55, 3.0, 0.0),
    "wallpaper_stripes": (
        PATTERN_STRIPES,
        [(0.84, 0.80, 0.70), (0.74, 0.80, 0.74), (0.80, 0.78, 0.86)],
        0.45,
        2.5,
        0.22,
    ),
    "plaster": (PATTERN_NOISE, [(0.88, 0.86, 0.80), (0.80, 0.84, 0.86), (0.86, 0.82, 0.78)], 0.60, 5.0, 0.0),
    "wall_tiles": (PATTERN_TILES, [(0.80, 0.86, 0.88), (0.86, 0.86, 0.82)], 0.40, 3.0, 0.20),
    "ceiling": (PATTERN_NOISE, [(0.92, 0.92, 0.90)], 0.50, 4.0, 0.0),
    "wood": (PATTERN_PLANKS, [(0.50, 0.32, 0.18), (0.62, 0.45, 0.28), (0.36, 0.24, 0.16)], 0.45, 3.0, 0.10),
    "fabric": (
        PATTERN_NOISE,
        [(0.30, 0.38, 0.55), (0.55, 0.28, 0.25), (0.35, 0.50, 0.35), (0.50, 0.48, 0.45)],
        0.65,
        5.0,
        0.0,
    ),
    "white_appliance": (PATTERN_NOISE, [(0.86, 0.87, 0.88), (0.80, 0.80, 0.78)], 0.35, 3.0, 0.0),
    "metal": (PATTERN_STRIPES, [(0.55, 0.57, 0.60), (0.35, 0.36, 0.38)], 0.40, 4.0, 0.05),
    "ceramic": (PATTERN_NOISE, [(0.93, 0.93, 0.92)], 0.30, 4.0, 0.0),
    "screen": (PATTERN_SPOTS, [(0.10, 0.12, 0.16), (0.15, 0.18, 0.25)], 0.80, 4.0, 0.0),
    "linen": (PATTERN_STRIPES, [(0.86, 0.84, 0.80), (0.70, 0.78, 0.86), (0.86, 0.74, 0.74)], 0.40, 5.0, 0.12),
    "leaves": (PATTERN_SPOTS, [(0.20, 0.45, 0.18), (0.28, 0.52, 0.22)], 0.80, 7.0, 0.0),
    "terracotta": (PATTERN_NOISE, [(0.66, 0.36, 0.24)], 0.45, 6.0, 0.0),
    "books": (PATTERN_STRIPES, [(0.55, 0.20, 0.18), (0.20, 0.30, 0.55), (0.25, 0.45, 0.25)], 0.90, 6.0, 0.04),
    "glass": (PATTERN_SPOTS, [(0.62, 0.76, 0.90), (0.70, 0.82, 0.92)], 0.50, 1.5, 0.0),
    "art": (PATTERN_SPOTS, [(0.85, 0.55, 0.25), (0.25, 0.55, 0.75), (0.75, 0.30, 0.45)], 0.95, 6.0, 0.0),
    "shade": (PATTERN_NOISE, [(0.95, 0.88, 0.70)], 0.35, 6.0, 0.0),
}


@dataclass
class MaterialTable:
    """Per-material texture parameters, as arrays indexed by material id (vectorised shading)."""

    pattern: list[int] = field(default_factory=list)
    colour_a: list[tuple[float, float, float]] = field(default_factory=list)
    colour_b: list[tuple[float, float, float]] = field(default_factory=list)
    frequency: list[float] = field(default_factory=list)
    scale: list[float] = field(default_factory=list)
    offset: list[tuple[float, float]] = field(default_factory=list)

    def add(self, palette: str, rng: np.random.Generator) -> int:
        """A new material drawn from ``palette`` (colours jittered); returns its id."""
        pattern, colours, contrast, frequency, scale = PALETTES[palette]
        base = np.asarray(colours[int(rng.integers(len(colours)))], dtype=np.float64)
        base = np.clip(base * rng.uniform(0.92, 1.08, size=3), 0.0, 1.0)
        # The second colour is darker (and slightly hue-shifted): strong, multi-octave contrast.
        dark = np.clip(base * (1.0 - contrast) + rng.uniform(-0.05, 0.05, size=3), 0.0, 1.0)
        self.pattern.append(pattern)
        self.colour_a.append(tuple(base))
        self.colour_b.append(tuple(dark))
        self.frequency.append(frequency * rng.uniform(0.85, 1.15))
        self.scale.append(scale * rng.uniform(0.9, 1.1) if scale > 0 else 0.0)
        self.offset.append(tuple(rng.uniform(0.0, 1000.0, size=2)))
        return len(self.pattern) - 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "pattern": np.asarray(self.pattern, dtype=np.int32),
            "colour_a": np.asarray(self.colour_a, dtype=np.float32).reshape(-1, 3),
            "colour_b": np.asarray(self.colour_b, dtype=np.float32).reshape(-1, 3),
            "frequency": np.asarray(self.frequency, dtype=np.float32),
            "scale": np.asarray(self.scale, dtype=np.float32),
            "offset": np.asarray(self.offset, dtype=np.float32).reshape(-1, 2),
        }


# --- mesh building ----------------------------------------------------------------------------


@dataclass
class MeshBuilder:
    """Triangle soup with an instance id and a material id per triangle."""

    vertices: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)
    instance_ids: list[np.ndarray] = field(default_factory=list)
    material_ids: list[np.ndarray] = field(default_factory=list)
    n_vertices: int = 0

    def quad(
        self,
        origin: Sequence[float],
        u: Sequence[float],
        v: Sequence[float],
        normal: Sequence[float],
        instance_id: int,
        material_id: int,
    ) -> None:
        """Rectangle ``origin + s*u + t*v`` (s, t in [0, 1]) whose triangles face ``normal``."""
        o, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
        if np.linalg.norm(u) < 1e-9 or np.linalg.norm(v) < 1e-9:
            return
        verts = np.stack([o, o + u, o + u + v, o + v])
        tris = np.array([[0, 1, 2], [0, 2, 3]])
        if np.dot(np.cross(u, v), np.asarray(normal, dtype=np.float64)) < 0:
            tris = tris[:, ::-1]
        self.vertices.append(verts)
        self.triangles.append(tris + self.n_vertices)
        self.instance_ids.append(np.full(2, instance_id, dtype=np.int32))
        self.material_ids.append(np.full(2, material_id, dtype=np.int32))
        self.n_vertices += 4

    def box(self, box: Box, instance_id: int, material_id: int, skip_bottom: bool = False) -> None:
        """Axis-aligned box with outward-facing triangles."""
        x0, y0, z0, x1, y1, z1 = box
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        self.quad((x0, y0, z0), (dx, 0, 0), (0, 0, dz), (0, -1, 0), instance_id, material_id)
        self.quad((x0, y1, z0), (dx, 0, 0), (0, 0, dz), (0, 1, 0), instance_id, material_id)
        self.quad((x0, y0, z0), (0, dy, 0), (0, 0, dz), (-1, 0, 0), instance_id, material_id)
        self.quad((x1, y0, z0), (0, dy, 0), (0, 0, dz), (1, 0, 0), instance_id, material_id)
        self.quad((x0, y0, z1), (dx, 0, 0), (0, dy, 0), (0, 0, 1), instance_id, material_id)
        if not skip_bottom:
            self.quad((x0, y0, z0), (dx, 0, 0), (0, dy, 0), (0, 0, -1), instance_id, material_id)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self.vertices).astype(np.float64),
            np.concatenate(self.triangles).astype(np.int32),
            np.concatenate(self.instance_ids),
            np.concatenate(self.material_ids),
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
        return (*b[:, :3].min(axis=0), *b[:, 3:].max(axis=0))  # type: ignore[return-value]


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

    def instances(self) -> list[SceneInstance]:
        """Ground-truth instances: one region per room, then the furniture objects."""
        out = [
            SceneInstance(r.instance_id, r.class_name, "region", r.name, tuple(float(v) for v in r.box))
            for r in self.rooms
        ]
        out += [
            SceneInstance(f.instance_id, f.class_name, "object", f.room, tuple(round(float(v), 6) for v in f.box))
            for f in self.furniture
        ]
        return sorted(out, key=lambda i: i.id)

    def scene_rooms(self) -> list[SceneRoom]:
        return [SceneRoom(r.name, r.class_name, tuple(float(v) for v in r.box)) for r in self.rooms]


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


# --- furniture catalogue ----------------------------------------------------------------------
# Each spec: class (RAM tag), size (width along the wall, depth from the wall, height), placement,
# shape, palette, probability. Placement "wall": back against a wall; "centre": near the room
# centre; "mounted": on a wall at height z0; "window": on an exterior wall.


@dataclass(frozen=True)
class Spec:
    class_name: str
    size: tuple[float, float, float]
    placement: str
    shape: str
    palette: str
    probability: float = 1.0
    z0: float = 0.0
    on_top: tuple["Spec", ...] = ()
    chairs: int = 0


CHAIR = Spec("chair", (0.45, 0.48, 0.9), "around", "chair", "wood")
OFFICE_CHAIR = Spec("office chair", (0.55, 0.55, 1.0), "front", "chair", "fabric")  # in front of a desk
ROOM_FURNITURE: dict[str, tuple[Spec, ...]] = {
    "kitchen": (
        Spec("fridge", (0.7, 0.68, 1.8), "wall", "fridge", "white_appliance"),
        Spec("oven", (0.6, 0.6, 0.9), "wall", "oven", "metal"),
        Spec("sink", (0.8, 0.6, 0.9), "wall", "sink", "white_appliance"),
        Spec(
            "kitchen cabinet",
            (1.2, 0.6, 0.9),
            "wall",
            "cabinet",
            "wood",
            on_top=(Spec("microwave", (0.5, 0.38, 0.3), "top", "oven", "metal"),),
        ),
        Spec("table", (1.1, 0.75, 0.75), "centre", "table", "wood", probability=0.8, chairs=2),
        Spec("houseplant", (0.4, 0.4, 0.9), "wall", "plant", "leaves", probability=0.5),
    ),
    "living room": (
        Spec("couch", (2.0, 0.9, 0.85), "wall", "couch", "fabric"),
        Spec(
            "tv cabinet",
            (1.5, 0.45, 0.5),
            "wall",
            "cabinet",
            "wood",
            on_top=(Spec("television", (1.2, 0.12, 0.7), "top", "tv", "screen"),),
        ),
        Spec("side table", (1.0, 0.6, 0.45), "centre", "table", "wood"),
        Spec("armchair", (0.85, 0.85, 0.9), "wall", "couch", "fabric", probability=0.7),
        Spec("bookshelf", (1.0, 0.35, 1.9), "wall", "bookshelf", "wood", probability=0.8),
        Spec("lamp", (0.4, 0.4, 1.6), "wall", "lamp", "shade", probability=0.8),
        Spec("houseplant", (0.5, 0.5, 1.1), "wall", "plant", "leaves", probability=0.8),
        Spec("picture frame", (0.9, 0.04, 0.6), "mounted", "panel", "art", z0=1.35, probability=0.8),
    ),
    "bedroom": (
        Spec("bed", (1.6, 2.0, 1.0), "wall", "bed", "linen"),
        Spec(
            "nightstand",
            (0.45, 0.4, 0.55),
            "wall",
            "cabinet",
            "wood",
            on_top=(Spec("lamp", (0.25, 0.25, 0.45), "top", "lamp", "shade"),),
        ),
        Spec("closet", (1.2, 0.6, 2.1), "wall", "cabinet", "wood"),
        Spec("dresser", (1.0, 0.5, 0.9), "wall", "cabinet", "wood", probability=0.6),
        Spec("picture frame", (0.7, 0.04, 0.5), "mounted", "panel", "art", z0=1.4, probability=0.6),
    ),
    "bathroom": (
        Spec("toilet bowl", (0.42, 0.68, 0.8), "wall", "toilet", "ceramic"),
        Spec("tub", (1.6, 0.75, 0.55), "wall", "tub", "ceramic"),
        Spec("bathroom sink", (0.6, 0.45, 0.85), "wall", "sink", "ceramic"),
        Spec("mirror", (0.6, 0.03, 0.8), "mounted", "panel", "glass", z0=1.2),
        Spec("towel", (0.5, 0.05, 0.7), "mounted", "panel", "linen", z0=1.0, probability=0.7),
    ),
    "office": (
        Spec(
            "office desk",
            (1.4, 0.7, 0.75),
            "wall",
            "table",
            "wood",
            on_top=(Spec("computer monitor", (0.6, 0.2, 0.45), "top", "monitor", "screen"),),
        ),
        OFFICE_CHAIR,
        Spec("bookshelf", (1.0, 0.35, 1.9), "wall", "bookshelf", "wood"),
        Spec("houseplant", (0.45, 0.45, 1.0), "wall", "plant", "leaves", probability=0.7),
        Spec("lamp", (0.4, 0.4, 1.6), "wall", "lamp", "shade", probability=0.6),
        Spec("picture frame", (0.8, 0.04, 0.6), "mounted", "panel", "art", z0=1.4, probability=0.6),
    ),
    "dining room": (
        Spec("table", (1.6, 0.9, 0.75), "centre", "table", "wood", chairs=4),
        Spec("cabinet", (1.2, 0.45, 0.9), "wall", "cabinet", "wood"),
        Spec("houseplant", (0.5, 0.5, 1.2), "wall", "plant", "leaves", probability=0.8),
        Spec("picture frame", (1.0, 0.04, 0.7), "mounted", "panel", "art", z0=1.3),
        Spec("lamp", (0.4, 0.4, 1.6), "wall", "lamp", "shade", probability=0.5),
    ),
    "hallway": (
        Spec("bench", (1.2, 0.4, 0.45), "wall", "table", "wood"),
        Spec("shelf", (1.0, 0.3, 1.2), "wall", "bookshelf", "wood", probability=0.8),
        Spec("houseplant", (0.45, 0.45, 1.0), "wall", "plant", "leaves", probability=0.8),
        Spec("mirror", (0.7, 0.03, 1.0), "mounted", "panel", "glass", z0=1.0, probability=0.7),
        Spec("picture frame", (0.8, 0.04, 0.6), "mounted", "panel", "art", z0=1.4, probability=0.8),
    ),
}
FLOOR_PALETTE = {"kitchen": "tile_floor", "bathroom": "tile_floor", "bedroom": "carpet"}
WALL_PALETTE = {"bathroom": "wall_tiles", "kitchen": "wall_tiles"}
WINDOW = Spec("window", (1.2, 0.04, 1.2), "window", "window", "glass", z0=0.9)


def _parts(shape: str, w: float, d: float, h: float) -> list[tuple[Box, str]]:
    """Parts of a furniture shape in local coordinates (x along the wall 0..w, y from the wall
    0..d, z up 0..h), each with a role ("main" uses the item's palette, others fixed palettes)."""
    if shape == "table":
        top, leg = 0.05, 0.06
        parts = [((0, 0, h - top, w, d, h), "main")]
        for x0 in (0.04, w - 0.04 - leg):
            for y0 in (0.04, d - 0.04 - leg):
                parts.append(((x0, y0, 0, x0 + leg, y0 + leg, h - top), "main"))
        return parts
    if shape == "chair":
        seat_z, leg = 0.45, 0.05
        parts = [((0, 0.05, seat_z - 0.05, w, d, seat_z), "main"), ((0, 0, seat_z, w, 0.06, h), "main")]
        for x0 in (0.02, w - 0.02 - leg):
            for y0 in (0.05, d - leg):
                parts.append(((x0, y0, 0, x0 + leg, y0 + leg, seat_z - 0.05), "main"))
        return parts
    if shape == "couch":
        seat = 0.45
        return [
            ((0, 0, 0.1, w, d, seat), "main"),
            ((0, 0, seat, w, 0.22, h), "main"),
            ((0, 0.22, seat, 0.18, d, seat + 0.2), "main"),
            ((w - 0.18, 0.22, seat, w, d, seat + 0.2), "main"),
            ((0.05, 0.05, 0, w - 0.05, d - 0.05, 0.1), "dark_wood"),
        ]
    if shape == "bed":
        # Head against the wall: x along the wall is the bed's width, y its length.
        return [
            ((0, 0, 0, w, d, 0.3), "dark_wood"),
            ((0.03, 0.05, 0.3, w - 0.03, d - 0.03, 0.52), "main"),
            ((0, 0, 0, w, 0.08, h), "dark_wood"),
            ((0.15, 0.12, 0.52, w / 2 - 0.05, 0.5, 0.64), "pillow"),
            ((w / 2 + 0.05, 0.12, 0.52, w - 0.15, 0.5, 0.64), "pillow"),
            ((0.02, 0.9, 0.3, w - 0.02, d - 0.01, 0.56), "blanket"),
        ]
    if shape == "cabinet":
        return [
            ((0, 0, 0.05, w, d, h), "main"),
            ((0.02, d - 0.01, 0.3 * h, w - 0.02, d + 0.01, 0.33 * h), "metal"),
            ((0.03, 0.03, 0, w - 0.03, d - 0.03, 0.05), "dark_wood"),
        ]
    if shape == "fridge":
        return [
            ((0, 0, 0, w, d, h), "main"),
            ((0, d, 0.62 * h, w, d + 0.01, 0.635 * h), "metal"),
            ((w - 0.1, d, 0.68 * h, w - 0.07, d + 0.04, 0.85 * h), "metal"),
        ]
    if shape == "oven":
        return [((0, 0, 0, w, d, h), "main"), ((0.06, d, 0.15 * h, w - 0.06, d + 0.01, 0.7 * h), "screen")]
    if shape == "sink":
        return [
            ((0, 0, 0, w, d, h - 0.05), "main"),
            ((0, 0, h - 0.05, w, d, h), "counter"),
            ((w / 2 - 0.03, 0.03, h, w / 2 + 0.03, 0.1, h + 0.25), "metal"),
        ]
    if shape == "bookshelf":
        side = 0.03
        parts = [((0, 0, 0, side, d, h), "main"), ((w - side, 0, 0, w, d, h), "main"), ((0, 0, 0, w, 0.02, h), "main")]
        n_shelves = max(2, int(h / 0.38))
        for k in range(n_shelves + 1):
            z = k * (h - 0.03) / n_shelves
            parts.append(((side, 0, z, w - side, d, z + 0.03), "main"))
            if k < n_shelves:
                parts.append(((side + 0.02, 0.03, z + 0.03, w - side - 0.1, d - 0.05, z + 0.28), "books"))
        return parts
    if shape == "lamp":
        return [
            ((w * 0.3, d * 0.3, 0, w * 0.7, d * 0.7, 0.04), "metal"),
            ((w * 0.45, d * 0.45, 0.04, w * 0.55, d * 0.55, h * 0.75), "metal"),
            ((0, 0, h * 0.75, w, d, h), "main"),
        ]
    if shape == "plant":
        return [((w * 0.2, d * 0.2, 0, w * 0.8, d * 0.8, h * 0.35), "terracotta"), ((0, 0, h * 0.35, w, d, h), "main")]
    if shape == "tv":
        return [((0, d * 0.3, 0.06, w, d, h), "main"), ((w * 0.4, 0, 0, w * 0.6, d, 0.06), "metal")]
    if shape == "monitor":
        return [((0, d * 0.5, 0.12, w, d, h), "main"), ((w * 0.45, d * 0.2, 0, w * 0.55, d * 0.5, 0.12), "metal")]
    if shape == "toilet":
        return [((0, 0, 0, w, 0.2, h), "main"), ((0.05, 0.2, 0, w - 0.05, d, 0.42), "main")]
    if shape == "tub":
        rim = 0.08
        return [
            ((0, 0, 0, w, rim, h), "main"),
            ((0, d - rim, 0, w, d, h), "main"),
            ((0, rim, 0, rim, d - rim, h), "main"),
            ((w - rim, rim, 0, w, d - rim, h), "main"),
            ((rim, rim, 0, w - rim, d - rim, 0.12), "main"),
        ]
    if shape == "window":
        f = 0.06
        return [
            ((f, 0, f, w - f, d, h - f), "main"),
            ((0, 0, 0, w, d + 0.01, f), "frame"),
            ((0, 0, h - f, w, d + 0.01, h), "frame"),
            ((0, 0, f, f, d + 0.01, h - f), "frame"),
            ((w - f, 0, f, w, d + 0.01, h - f), "frame"),
            ((w / 2 - 0.02, 0, f, w / 2 + 0.02, d + 0.01, h - f), "frame"),
        ]
    if shape == "panel":
        f = 0.03
        return [((f, 0, f, w - f, d, h - f), "main"), ((0, 0, 0, w, d * 0.8, h), "frame")]
    raise ValueError(f"unknown furniture shape {shape!r}")


ROLE_PALETTES = {
    "dark_wood": "wood",
    "pillow": "linen",
    "blanket": "fabric",
    "metal": "metal",
    "counter": "tile_floor",
    "books": "books",
    "terracotta": "terracotta",
    "frame": "wood",
    "screen": "screen",
}


def _to_world(local: Box, origin_xy: np.ndarray, inward: np.ndarray, z_base: float) -> Box:
    """A local part box to world: x along the wall (inward rotated -90 degrees), y inward."""
    along = np.array([inward[1], -inward[0]])
    corners = []
    for lx in (local[0], local[3]):
        for ly in (local[1], local[4]):
            corners.append(origin_xy + lx * along + ly * inward)
    c = np.array(corners)
    return (
        float(c[:, 0].min()),
        float(c[:, 1].min()),
        z_base + local[2],
        float(c[:, 0].max()),
        float(c[:, 1].max()),
        z_base + local[5],
    )


def _union(boxes: Sequence[Box]) -> Box:
    b = np.asarray(boxes, dtype=np.float64)
    return tuple(float(x) for x in (*b[:, :3].min(axis=0), *b[:, 3:].max(axis=0)))  # type: ignore[return-value]


def _boxes_overlap(a: Box, b: Box, margin: float = 0.0) -> bool:
    return all(a[i] < b[i + 3] + margin and b[i] < a[i + 3] + margin for i in range(3))


def _inside_xy(box: Box, xy: np.ndarray, margin: float) -> np.ndarray:
    return (
        (xy[:, 0] > box[0] - margin)
        & (xy[:, 0] < box[3] + margin)
        & (xy[:, 1] > box[1] - margin)
        & (xy[:, 1] < box[4] + margin)
    )


WALL_INWARD = (np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), np.array([1.0, 0.0]))


def _wall_geometry(room: Room, side: int) -> tuple[np.ndarray, float]:
    """Origin (start corner, xy) and length of wall ``side`` (0: y=ymin, 1: x=xmax, 2: y=ymax,
    3: x=xmin); the wall runs from the origin along ``inward`` rotated by -90 degrees."""
    x0, y0, _, x1, y1, _ = room.box
    if side == 0:
        return np.array([x0, y0]), x1 - x0
    if side == 1:
        return np.array([x1, y0]), y1 - y0
    if side == 2:
        return np.array([x1, y1]), x1 - x0
    return np.array([x0, y1]), y1 - y0


class _Placer:
    """Places furniture in one room without overlaps, out of door zones and off the walk."""

    def __init__(self, room: Room, doors: list[Door], walk_xy: np.ndarray, rng: np.random.Generator) -> None:
        self.room = room
        self.rng = rng
        self.occupied: list[Box] = []
        self.walk_xy = walk_xy
        h = room.box[5]
        for door in doors:
            if room.index not in (door.room_a, door.room_b):
                continue
            c = door.centre_xy
            half = (door.hi - door.lo) / 2 + 0.25
            if door.axis == 0:
                self.occupied.append((c[0] - 1.1, c[1] - half, 0.0, c[0] + 1.1, c[1] + half, h))
            else:
                self.occupied.append((c[0] - half, c[1] - 1.1, 0.0, c[0] + half, c[1] + 1.1, h))

    def _free(self, parts: list[Box], tall: bool) -> bool:
        whole = (
            min(p[0] for p in parts),
            min(p[1] for p in parts),
            min(p[2] for p in parts),
            max(p[3] for p in parts),
            max(p[4] for p in parts),
            max(p[5] for p in parts),
        )
        rb = self.room.box
        if whole[0] < rb[0] - 1e-6 or whole[1] < rb[1] - 1e-6 or whole[3] > rb[3] + 1e-6 or whole[4] > rb[4] + 1e-6:
            return False
        if any(_boxes_overlap(whole, o, 0.05) for o in self.occupied):
            return False
        if tall and np.any(_inside_xy(whole, self.walk_xy, 0.3)):
            return False
        return True

    def try_wall(
        self, spec: Spec, sides: Sequence[int] | None = None, z_base: float = 0.0, tries: int = 40
    ) -> tuple[list[tuple[Box, str]], np.ndarray] | None:
        w, d, h = spec.size
        local = _parts(spec.shape, w, d, h)
        for _ in range(tries):
            side = int(self.rng.choice(sides if sides is not None else 4))
            origin, length = _wall_geometry(self.room, side)
            if length < w + 0.1:
                continue
            inward = WALL_INWARD[side]
            along = np.array([inward[1], -inward[0]])
            t = float(self.rng.uniform(0.05, length - w - 0.05))
            start = origin + t * along + 0.002 * inward
            parts = [(_to_world(b, start, inward, z_base), role) for b, role in local]
            if self._free([p for p, _ in parts], tall=z_base + h > 1.15 and spec.placement != "mounted"):
                return parts, inward
        return None

    def try_centre(self, spec: Spec, tries: int = 40) -> tuple[list[tuple[Box, str]], np.ndarray] | None:
        w, d, h = spec.size
        local = _parts(spec.shape, w, d, h)
        c = self.room.centre_xy
        for _ in range(tries):
            inward = WALL_INWARD[int(self.rng.integers(4))]
            along = np.array([inward[1], -inward[0]])
            centre = c + self.rng.uniform(-0.3, 0.3, size=2)
            start = centre - along * w / 2 - inward * d / 2
            parts = [(_to_world(b, start, inward, 0.0), role) for b, role in local]
            if self._free([p for p, _ in parts], tall=h > 1.15):
                return parts, inward
        return None

    def place_facing(self, spec: Spec, target: Box, side: int, offset: float) -> list[tuple[Box, str]] | None:
        """A chair-like item beside ``target`` on ``side`` (0..3), facing it, shifted ``offset``."""
        w, d, h = spec.size
        local = _parts(spec.shape, w, d, h)
        tx0, ty0, _, tx1, ty1, _ = target
        gap = 0.12
        if side == 0:  # below (smaller y), facing +y
            inward, centre = np.array([0.0, 1.0]), np.array([(tx0 + tx1) / 2 + offset, ty0 - gap - d / 2])
        elif side == 1:
            inward, centre = np.array([-1.0, 0.0]), np.array([tx1 + gap + d / 2, (ty0 + ty1) / 2 + offset])
        elif side == 2:
            inward, centre = np.array([0.0, -1.0]), np.array([(tx0 + tx1) / 2 + offset, ty1 + gap + d / 2])
        else:
            inward, centre = np.array([1.0, 0.0]), np.array([tx0 - gap - d / 2, (ty0 + ty1) / 2 + offset])
        along = np.array([inward[1], -inward[0]])
        start = centre - along * w / 2 - inward * d / 2
        parts = [(_to_world(b, start, inward, 0.0), role) for b, role in local]
        return parts if self._free([p for p, _ in parts], tall=False) else None

    def place_on_top(self, spec: Spec, parent: Box, inward: np.ndarray) -> list[tuple[Box, str]] | None:
        w, d, h = spec.size
        pw = abs(parent[3] - parent[0]) if inward[0] == 0 else abs(parent[4] - parent[1])
        pd = abs(parent[4] - parent[1]) if inward[0] == 0 else abs(parent[3] - parent[0])
        if w > pw or d > pd:
            return None
        along = np.array([inward[1], -inward[0]])
        centre = np.array([(parent[0] + parent[3]) / 2, (parent[1] + parent[4]) / 2])
        back_offset = -(pd - d) / 2 + 0.03  # pushed towards the back (the wall)
        start = centre - along * w / 2 - inward * d / 2 + inward * back_offset
        parts = [(_to_world(b, start, inward, parent[5]), role) for b, role in _parts(spec.shape, w, d, h)]
        whole = _union([p for p, _ in parts])
        if any(_boxes_overlap(whole, o, 0.0) for o in self.occupied if tuple(o) != tuple(parent)):
            return None  # e.g. a lamp on a nightstand under a window
        return parts


# --- walk -------------------------------------------------------------------------------------


def _orbit_axes(room: Room) -> tuple[float, float]:
    x0, y0, _, x1, y1, _ = room.box
    half_x, half_y = (x1 - x0) / 2 - WALL_CLEARANCE_M, (y1 - y0) / 2 - WALL_CLEARANCE_M
    return (float(np.clip(half_x, 0.35, MAX_ORBIT_M)), float(np.clip(half_y, 0.35, MAX_ORBIT_M)))


def _walk(rooms: list[Room], order: list[int], doors_between: dict[tuple[int, int], Door]) -> np.ndarray:
    """Dense walk samples (x, y, yaw): in every room an inward-looking orbit (an ellipse around
    the centre, camera looking at the centre), joined by straight walks through the doors.

    The orbit of a room starts where the entry door's ray from the centre meets the ellipse and
    ends opposite the exit door, so the camera looks where it walks at both joins. It takes the
    shorter way round unless that is under a quarter turn; the first and last rooms get half a
    turn, a single room a full turn.
    """
    samples: list[np.ndarray] = []

    def orbit_point(room: Room, phi: float) -> np.ndarray:
        ax, ay = _orbit_axes(room)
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
        ax, ay = _orbit_axes(room)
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


# --- generation -------------------------------------------------------------------------------


def generate_apartment(
    seed: int = 0, n_rooms: int = 4, room_classes: Sequence[str] | None = None, extra_door_probability: float = 0.35
) -> Apartment:
    """A seeded apartment of ``n_rooms`` (1..10) rooms with doors, furniture and one mesh.

    The same arguments always give the same apartment (numpy ``default_rng(seed)``).
    ``room_classes`` overrides the room tags (default: the first rooms of ``ROOM_CLASS_ORDER``,
    shuffled onto the grid by the seed).
    """
    if not 1 <= int(n_rooms) <= MAX_ROOMS:
        raise InputError(f"--rooms {n_rooms}: an apartment has 1 to {MAX_ROOMS} rooms; pick a count in that range")
    n_rooms = int(n_rooms)
    rng = np.random.default_rng(seed)
    classes = list(room_classes) if room_classes is not None else list(ROOM_CLASS_ORDER[:n_rooms])
    if len(classes) != n_rooms:
        raise InputError(f"room_classes has {len(classes)} entries for {n_rooms} rooms; give one class per room")
    unknown = [c for c in classes if c not in ROOM_FURNITURE]
    if unknown:
        raise InputError(f"unknown room class {unknown[0]!r}; use one of {sorted(ROOM_FURNITURE)}")
    classes = [classes[i] for i in rng.permutation(n_rooms)]
    names = _room_names(classes)
    height = float(round(rng.uniform(2.5, 2.8), 3))

    cells = _grid_cells(n_rooms)
    n_rows = max(r for r, _ in cells) + 1
    n_cols = max(c for _, c in cells) + 1
    col_widths = np.round(rng.uniform(3.2, 4.8, size=n_cols), 2)
    row_depths = np.round(rng.uniform(3.2, 4.6, size=n_rows), 2)
    col_x = np.concatenate([[0.0], np.cumsum(col_widths)])
    row_y = np.concatenate([[0.0], np.cumsum(row_depths)])
    half_t = WALL_THICKNESS_M / 2
    rooms: list[Room] = []
    for i, (r, c) in enumerate(cells):
        box = (
            round(float(col_x[c] + half_t), 6),
            round(float(row_y[r] + half_t), 6),
            0.0,
            round(float(col_x[c + 1] - half_t), 6),
            round(float(row_y[r + 1] - half_t), 6),
            height,
        )
        rooms.append(Room(i, names[i], classes[i], box, (r, c), instance_id=i + 1))

    # Doors: between consecutive rooms of the walk (snake order) and some other neighbours.
    order = list(range(n_rooms))
    doors: list[Door] = []
    doors_between: dict[tuple[int, int], Door] = {}

    def add_door(a: int, b: int) -> None:
        shared = _shared_wall(rooms[a], rooms[b])
        if shared is None:
            return
        axis, coord, lo, hi = shared
        centre = float(rng.uniform(lo + 0.35 + DOOR_WIDTH_M / 2, hi - 0.35 - DOOR_WIDTH_M / 2))
        door = Door(a, b, axis, coord, centre - DOOR_WIDTH_M / 2, centre + DOOR_WIDTH_M / 2)
        doors.append(door)
        doors_between[(a, b)] = doors_between[(b, a)] = door

    for a, b in zip(order[:-1], order[1:]):
        add_door(a, b)
    for a in range(n_rooms):
        for b in range(a + 2, n_rooms):
            if (a, b) not in doors_between and _shared_wall(rooms[a], rooms[b]) is not None:
                if rng.random() < extra_door_probability:
                    add_door(a, b)
    missing = [(a, b) for a, b in zip(order[:-1], order[1:]) if (a, b) not in doors_between]
    if missing:  # cannot happen with the grid layout; guard the walk's assumption
        raise RuntimeError(f"rooms {missing[0]} of the walk share no wall")

    walk = _walk(rooms, order, doors_between)

    materials = MaterialTable()
    mesh = MeshBuilder()
    _build_room_structure(rooms, doors, materials, mesh, rng)

    furniture: list[Furniture] = []
    next_id = n_rooms + 1
    for room in rooms:
        exterior = _exterior_sides(room, rooms)
        placer = _Placer(room, doors, walk[:, :2], rng)
        specs = list(ROOM_FURNITURE[room.class_name])
        if exterior and rng.random() < 0.85:
            specs.append(WINDOW)
        for spec in specs:
            if rng.random() >= spec.probability:
                continue
            placed = _place(placer, spec, exterior)
            if placed is None:
                continue
            parts, inward = placed
            item = _add_furniture(spec, parts, next_id, room, materials, mesh, rng)
            furniture.append(item)
            placer.occupied.append(item.box)
            next_id += 1
            for child in spec.on_top:
                child_parts = placer.place_on_top(child, item.box, inward)
                if child_parts is None:
                    continue
                child_item = _add_furniture(child, child_parts, next_id, room, materials, mesh, rng)
                furniture.append(child_item)
                placer.occupied.append(child_item.box)
                next_id += 1
            chair_sides = _chair_sides(spec.chairs, item.box)
            for side, offset in chair_sides:
                chair_parts = placer.place_facing(CHAIR, item.box, side, offset)
                if chair_parts is None:
                    continue
                chair = _add_furniture(CHAIR, chair_parts, next_id, room, materials, mesh, rng)
                furniture.append(chair)
                placer.occupied.append(chair.box)
                next_id += 1
            if spec.class_name in ("office desk",):
                _place_desk_chair(placer, item, inward, next_id, room, materials, mesh, rng, furniture)
                if furniture[-1].instance_id == next_id:
                    next_id += 1

    vertices, triangles, tri_instance, tri_material = mesh.arrays()
    lights = np.array([[*r.centre_xy, height - 0.3] for r in rooms])
    return Apartment(
        seed=int(seed),
        height=height,
        rooms=rooms,
        doors=doors,
        furniture=furniture,
        walk_order=order,
        walk_xy_yaw=walk,
        vertices=vertices,
        triangles=triangles,
        triangle_instance=tri_instance,
        triangle_material=tri_material,
        materials=materials,
        lights=lights,
    )


def _exterior_sides(room: Room, rooms: list[Room]) -> list[int]:
    """Walls of ``room`` with no room behind them (candidates for windows)."""
    r, c = room.grid_cell
    cells = {other.grid_cell for other in rooms}
    neighbour = {0: (r - 1, c), 1: (r, c + 1), 2: (r + 1, c), 3: (r, c - 1)}
    return [side for side, cell in neighbour.items() if cell not in cells]


def _place(placer: _Placer, spec: Spec, exterior: list[int]) -> tuple[list[tuple[Box, str]], np.ndarray] | None:
    if spec.placement == "wall":
        return placer.try_wall(spec)
    if spec.placement == "centre":
        return placer.try_centre(spec)
    if spec.placement == "mounted":
        return placer.try_wall(spec, z_base=spec.z0)
    if spec.placement == "window":
        return placer.try_wall(spec, sides=exterior, z_base=spec.z0) if exterior else None
    if spec.placement in ("around", "front", "top"):
        return None  # placed relative to a parent
    raise ValueError(f"unknown placement {spec.placement!r}")


def _chair_sides(n_chairs: int, table: Box) -> list[tuple[int, float]]:
    """(side, offset) of the chairs around a table: long sides first."""
    if n_chairs <= 0:
        return []
    long_is_x = (table[3] - table[0]) >= (table[4] - table[1])
    long_sides = (0, 2) if long_is_x else (1, 3)
    short_sides = (1, 3) if long_is_x else (0, 2)
    sides = [(long_sides[0], 0.0), (long_sides[1], 0.0), (short_sides[0], 0.0), (short_sides[1], 0.0)]
    if n_chairs >= 4 and max(table[3] - table[0], table[4] - table[1]) > 1.4:
        sides = [(long_sides[0], -0.35), (long_sides[0], 0.35), (long_sides[1], -0.35), (long_sides[1], 0.35)]
    return sides[:n_chairs]


def _place_desk_chair(
    placer: _Placer,
    desk: Furniture,
    inward: np.ndarray,
    instance_id: int,
    room: Room,
    materials: MaterialTable,
    mesh: MeshBuilder,
    rng: np.random.Generator,
    furniture: list[Furniture],
) -> None:
    spec = OFFICE_CHAIR
    # The side of the desk that faces the room: inward (0,1) -> chair on the +y side, facing -y.
    side = {(0.0, 1.0): 2, (-1.0, 0.0): 3, (0.0, -1.0): 0, (1.0, 0.0): 1}[(float(inward[0]), float(inward[1]))]
    parts = placer.place_facing(spec, desk.box, side, 0.0)
    if parts is None:
        return
    item = _add_furniture(spec, parts, instance_id, room, materials, mesh, rng)
    furniture.append(item)
    placer.occupied.append(item.box)


def _add_furniture(
    spec: Spec,
    parts: list[tuple[Box, str]],
    instance_id: int,
    room: Room,
    materials: MaterialTable,
    mesh: MeshBuilder,
    rng: np.random.Generator,
) -> Furniture:
    main = materials.add(spec.palette, rng)
    role_material: dict[str, int] = {"main": main}
    world_parts: list[tuple[Box, int]] = []
    for box, role in parts:
        if role not in role_material:
            role_material[role] = materials.add(ROLE_PALETTES[role], rng)
        mid = role_material[role]
        mesh.box(box, instance_id, mid)
        world_parts.append((box, mid))
    return Furniture(instance_id, spec.class_name, room.name, world_parts)


def _build_room_structure(
    rooms: list[Room], doors: list[Door], materials: MaterialTable, mesh: MeshBuilder, rng: np.random.Generator
) -> None:
    """Floor, ceiling, walls with door openings, jambs and thresholds of every room; all
    triangles face the room interior and carry the room's region instance id."""
    t_half = WALL_THICKNESS_M / 2
    for room in rooms:
        rid = room.instance_id
        x0, y0, _, x1, y1, h = room.box
        floor = materials.add(FLOOR_PALETTE.get(room.class_name, "wood_floor"), rng)
        wall_palette = WALL_PALETTE.get(room.class_name) or str(
            rng.choice(["wallpaper_spots", "wallpaper_stripes", "plaster"])
        )
        wall = materials.add(wall_palette, rng)
        ceiling = materials.add("ceiling", rng)
        jamb = materials.add("wood", rng)
        mesh.quad((x0, y0, 0), (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, 1), rid, floor)
        mesh.quad((x0, y0, h), (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, -1), rid, ceiling)
        for side in range(4):
            origin, length = _wall_geometry(room, side)
            inward = WALL_INWARD[side]
            along = np.array([inward[1], -inward[0]])
            # Door openings on this wall, as intervals of the along-wall coordinate.
            openings = []
            for door in doors:
                if room.index not in (door.room_a, door.room_b):
                    continue
                wall_axis = 1 if side in (0, 2) else 0  # wall perpendicular to y for sides 0/2
                if door.axis != wall_axis:
                    continue
                wall_coord = origin[1] if wall_axis == 1 else origin[0]
                if abs(door.wall_coord - wall_coord) > WALL_THICKNESS_M:
                    continue
                # along-wall coordinate of the door interval
                a0 = (
                    np.dot(np.array([door.lo, wall_coord]) - origin, along)
                    if wall_axis == 1
                    else np.dot(np.array([wall_coord, door.lo]) - origin, along)
                )
                a1 = (
                    np.dot(np.array([door.hi, wall_coord]) - origin, along)
                    if wall_axis == 1
                    else np.dot(np.array([wall_coord, door.hi]) - origin, along)
                )
                openings.append((min(a0, a1), max(a0, a1), door.height))
            openings.sort()
            o3 = np.array([origin[0], origin[1], 0.0])
            a3 = np.array([along[0], along[1], 0.0])
            n3 = np.array([inward[0], inward[1], 0.0])
            cursor = 0.0
            for lo, hi, dh in openings:
                mesh.quad(o3 + cursor * a3, (lo - cursor) * a3, (0, 0, h), n3, rid, wall)
                mesh.quad(o3 + lo * a3 + np.array([0, 0, dh]), (hi - lo) * a3, (0, 0, h - dh), n3, rid, wall)
                # Jambs (half the wall thickness on this room's side), lintel and threshold.
                back = -t_half * n3
                mesh.quad(o3 + lo * a3, back, (0, 0, dh), a3, rid, jamb)
                mesh.quad(o3 + hi * a3, back, (0, 0, dh), -a3, rid, jamb)
                mesh.quad(o3 + lo * a3 + np.array([0, 0, dh]), (hi - lo) * a3, back, (0, 0, -1), rid, jamb)
                mesh.quad(o3 + lo * a3, (hi - lo) * a3, back, (0, 0, 1), rid, floor)
                cursor = hi
            mesh.quad(o3 + cursor * a3, (length - cursor) * a3, (0, 0, h), n3, rid, wall)


# --- texturing and rendering ------------------------------------------------------------------


_NOISE_SIZE = 256  # small enough to stay in cache; periods of 256 cells are far beyond a room
_NOISE_MASK = _NOISE_SIZE - 1
# A fixed lattice of random values (seeded constant, part of the generator's definition).
_NOISE_TABLE = np.random.default_rng(20240917).random((_NOISE_SIZE, _NOISE_SIZE), dtype=np.float32)
_NOISE_FLAT = _NOISE_TABLE.ravel()


def _lattice(iu: np.ndarray, iv: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """Pseudo-random value in [0, 1) per integer lattice point and salt (table lookup)."""
    flat = ((iv + salt * 151) & _NOISE_MASK) * _NOISE_SIZE + ((iu + salt * 73) & _NOISE_MASK)
    return np.take(_NOISE_FLAT, flat)


def _value_noise(u: np.ndarray, v: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """2D value noise in [0, 1] with smooth (quintic) interpolation."""
    fu, fv = np.floor(u), np.floor(v)
    su, sv = u - fu, v - fv
    su = su * su * su * (su * (su * 6 - 15) + 10)
    sv = sv * sv * sv * (sv * (sv * 6 - 15) + 10)
    col0 = (fu.astype(np.int32) + salt * 73) & _NOISE_MASK
    row0 = ((fv.astype(np.int32) + salt * 151) & _NOISE_MASK) * _NOISE_SIZE
    col1 = (col0 + 1) & _NOISE_MASK
    row1 = (row0 + _NOISE_SIZE) & (_NOISE_SIZE * _NOISE_SIZE - 1)
    n00 = np.take(_NOISE_FLAT, row0 + col0)
    n10 = np.take(_NOISE_FLAT, row0 + col1)
    n01 = np.take(_NOISE_FLAT, row1 + col0)
    n11 = np.take(_NOISE_FLAT, row1 + col1)
    return (n00 + (n10 - n00) * su) * (1 - sv) + (n01 + (n11 - n01) * su) * sv


def _fbm(u: np.ndarray, v: np.ndarray, salt: np.ndarray, footprint: np.ndarray, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise around 0.5, band-limited to the pixel footprint.

    ``footprint``: size of a pixel on the surface in noise units. An octave whose cells are
    under about two pixels fades out (to its mean), so textures do not alias: the same surface
    point looks the same from near and far, which keeps SIFT features repeatable.
    """
    total = np.zeros_like(u)
    amplitude, norm, cell = 1.0, 0.0, 1.0
    for k in range(octaves):
        fade = np.clip(cell / (2.0 * footprint) - 1.0, 0.0, 1.0).astype(np.float32)
        total += np.float32(amplitude) * fade * (_value_noise(u, v, salt + 7 * k) - np.float32(0.5))
        norm += amplitude
        u = u * np.float32(2.03) + np.float32(17.1)
        v = v * np.float32(2.03) + np.float32(31.7)
        cell /= 2.03
        amplitude *= 0.72
    return np.float32(0.5) + total * np.float32(2.2 / norm)


def _edge(frac: np.ndarray, width: float, footprint: np.ndarray) -> np.ndarray:
    """Coverage in [0, 1] of the line occupying [0, ``width``) of every cell, box-filtered over
    a pixel of ``footprint`` centred at ``frac`` (all in cell units), so edges do not alias."""
    fp = np.clip(footprint, np.float32(1e-4), np.float32(1.0))
    lo, hi = frac - fp / 2, frac + fp / 2
    cover = np.clip(np.minimum(hi, width) - np.maximum(lo, 0.0), 0.0, None)
    cover += np.clip(np.minimum(hi, 1.0 + width) - np.maximum(lo, 1.0), 0.0, None)
    return np.clip(cover / fp, 0.0, 1.0)


def shade_hits(
    points: np.ndarray, normals: np.ndarray, material_ids: np.ndarray, apartment: Apartment, footprint_m: np.ndarray
) -> np.ndarray:
    """Colours (N, 3 float32 in [0, 1]) of surface points: world-anchored procedural texture
    (evaluated at the 3D point, band-limited to ``footprint_m``, the pixel's size on the surface
    in metres) times view-independent Lambert shading."""
    mats = apartment.materials.arrays()
    p = points.astype(np.float32)
    nrm = normals.astype(np.float32)
    axis = np.argmax(np.abs(nrm), axis=1)  # the plane's normal axis: texture coordinates are the other two
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    w = p[np.arange(len(p)), axis]
    fp_m = footprint_m.astype(np.float32)
    pattern = mats["pattern"][material_ids]
    freq = mats["frequency"][material_ids]
    scale = np.maximum(mats["scale"][material_ids], np.float32(1e-3))
    offset = mats["offset"][material_ids]
    salt = material_ids.astype(np.int32) * 131
    # The plane's own coordinate shifts the noise continuously, so parallel faces of one
    # material differ while each surface point keeps one colour from every view.
    uu = u * freq + offset[:, 0] + w * np.float32(0.731)
    vv = v * freq + offset[:, 1] + w * np.float32(0.519)
    noise = _fbm(uu, vv, salt, fp_m * freq, octaves=5)
    mix = noise.copy()
    # Pattern layers, each computed only on the points of materials that use it.
    sel = np.flatnonzero(pattern == PATTERN_PLANKS)
    if sel.size:
        # Boards run along u, one row of boards per ``scale`` of v, staggered seams every 1.2 m.
        su_, sv_, sc, sa, fp = u[sel], v[sel], scale[sel], salt[sel], fp_m[sel]
        row = np.floor(sv_ / sc)
        row_i = row.astype(np.int32)
        zero = np.zeros_like(row_i)
        along = (su_ + _lattice(row_i, zero, sa + 5) * np.float32(1.2)) / np.float32(1.2)
        board = np.floor(along)
        jitter = _lattice(row_i, board.astype(np.int32), sa + 1)
        grain = _fbm(uu[sel] * 0.25, vv[sel] * 4.0, sa + 3, fp * freq[sel] * 4.0, octaves=3)
        seam = np.maximum(_edge(sv_ / sc - row, 0.06, fp / sc), _edge(along - board, 0.01, fp / 1.2))
        value = 0.25 + 0.45 * jitter + 0.5 * (grain - 0.5) + 0.35 * (noise[sel] - 0.5)
        mix[sel] = value * (1 - seam) + seam
    sel = np.flatnonzero(pattern == PATTERN_TILES)
    if sel.size:
        su_, sv_, sc, fp = u[sel] / scale[sel], v[sel] / scale[sel], scale[sel], fp_m[sel] / scale[sel]
        cu, cv = np.floor(su_), np.floor(sv_)
        jitter = _lattice(cu.astype(np.int32), cv.astype(np.int32), salt[sel] + 1)
        grout = np.maximum(_edge(su_ - cu, 0.05, fp), _edge(sv_ - cv, 0.05, fp))
        value = 0.15 + 0.45 * jitter + 0.6 * (noise[sel] - 0.5)
        mix[sel] = value * (1 - grout) + 0.95 * grout
    sel = np.flatnonzero(pattern == PATTERN_SPOTS)
    if sel.size:
        blobs = _fbm(uu[sel] * 1.7 + 5.0, vv[sel] * 1.7 + 9.0, salt[sel] + 11, fp_m[sel] * freq[sel] * 1.7, octaves=3)
        spot = np.clip((blobs - 0.5) * 6.0, 0.0, 1.0)
        mix[sel] = 0.15 + 0.55 * spot + 0.45 * (noise[sel] - 0.5)
    sel = np.flatnonzero(pattern == PATTERN_STRIPES)
    if sel.size:
        sc = scale[sel]
        stripe_coord = np.where(axis[sel] == 2, p[sel, 0], u[sel]) / sc  # vertical stripes on walls
        cell = np.floor(stripe_coord)
        jitter = _lattice(cell.astype(np.int32), np.zeros_like(cell, dtype=np.int32), salt[sel] + 1)
        band = _edge(stripe_coord - cell, 0.5, fp_m[sel] / sc)
        mix[sel] = 0.2 + 0.35 * band + 0.25 * jitter + 0.5 * (noise[sel] - 0.5)
    mix = np.clip(mix, 0.0, 1.0)[:, None]
    albedo = mats["colour_a"][material_ids] * (1 - mix) + mats["colour_b"][material_ids] * mix

    # Lambert from one point light per room (no shadows), plus ambient; view-independent.
    diffuse = np.zeros(len(p), dtype=np.float32)
    for light in apartment.lights.astype(np.float32):  # a few lights, vectorised over points
        to_light = light[None, :] - p
        dist2 = np.einsum("ij,ij->i", to_light, to_light)
        cos = np.einsum("ij,ij->i", to_light, nrm) / np.sqrt(np.maximum(dist2, 1e-6))
        diffuse += np.clip(cos, 0.0, None) / (1.0 + dist2 / np.float32(2.2**2))
    light_level = 0.35 + 0.9 * np.clip(diffuse, 0.0, 1.2)
    return np.clip(albedo * light_level[:, None], 0.0, 1.0)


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
    apartment: Apartment, n_frames: int, metres_per_radian: float = 0.6, camera_height: float = CAMERA_HEIGHT_M
) -> np.ndarray:
    """``n_frames`` camera-to-world poses spaced evenly along the walk, where a metre of walking
    counts as much as ``1/metres_per_radian`` radians of turning (so both overlap between frames);
    the camera bobs slightly and looks 8-22 degrees down."""
    walk = apartment.walk_xy_yaw
    step = np.hypot(np.diff(walk[:, 0]), np.diff(walk[:, 1])) + metres_per_radian * np.abs(np.diff(walk[:, 2]))
    cost = np.concatenate([[0.0], np.cumsum(step)])
    targets = np.linspace(0.0, cost[-1], n_frames) if n_frames > 1 else np.array([0.0])
    x = np.interp(targets, cost, walk[:, 0])
    y = np.interp(targets, cost, walk[:, 1])
    yaw = np.interp(targets, cost, walk[:, 2])
    phase = targets / max(cost[-1], 1e-9) * 2 * math.pi * max(1.0, n_frames / 14.0)
    pitch = np.radians(-15.0 + 7.0 * np.sin(phase))
    z = camera_height + 0.04 * np.sin(1.7 * phase)
    return np.stack([camera_pose(*args) for args in zip(x, y, z, yaw, pitch)])


def default_intrinsics(width: int, height: int, hfov_deg: float = 80.0) -> Intrinsics:
    """Pinhole intrinsics with horizontal field of view ``hfov_deg``, square pixels, centred."""
    fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(fx, fx, width / 2.0, height / 2.0, int(width), int(height))


class Renderer:
    """Raycasts an apartment's mesh into RGB (supersampled), depth and instance ids."""

    def __init__(self, apartment: Apartment, intrinsics: Intrinsics, supersample: int = 1) -> None:
        import open3d as o3d

        self.o3d = o3d
        self.apartment = apartment
        self.intrinsics = intrinsics
        self.supersample = int(supersample)
        self.scene = raycasting_scene(apartment.vertices, apartment.triangles)
        self.centre_dirs = self._camera_dirs(1)
        self.sample_dirs = self._camera_dirs(self.supersample) if self.supersample > 1 else self.centre_dirs

    def _camera_dirs(self, s: int) -> np.ndarray:
        """Camera-frame ray directions with z = 1 (so t_hit is the z depth), (H*s, W*s, 3)."""
        K = self.intrinsics
        u = (np.arange(K.width * s) + 0.5) / s  # COLMAP convention: pixel centres at i + 0.5
        v = (np.arange(K.height * s) + 0.5) / s
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones_like(uu)], axis=-1)

    def _cast(self, dirs_cam: np.ndarray, T_world_cam: np.ndarray) -> dict[str, np.ndarray]:
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d = dirs_cam.reshape(-1, 3) @ R.T
        rays = np.concatenate([np.broadcast_to(t, d.shape), d], axis=1).astype(np.float32)
        hits = self.scene.cast_rays(self.o3d.core.Tensor(rays))
        out = {k: hits[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_normals")}
        out["origin"], out["dirs"] = t, d
        return out

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3), depth in metres float32 (H, W, 0 = no hit), instance ids uint16.

        Depth and instance ids come from the ray through each pixel centre; colour is the mean
        of ``supersample``^2 rays per pixel (the centre ray when ``supersample`` is 1).
        """
        K = self.intrinsics
        centre = self._cast(self.centre_dirs, T_world_cam)
        hit = np.isfinite(centre["t_hit"])
        depth = np.where(hit, centre["t_hit"], 0.0).astype(np.float32).reshape(K.height, K.width)
        tri = np.where(hit, centre["primitive_ids"], 0).astype(np.int64)
        labels = np.where(hit, self.apartment.triangle_instance[tri], 0).astype(np.uint16).reshape(K.height, K.width)

        s = self.supersample
        sample = centre if s == 1 else self._cast(self.sample_dirs, T_world_cam)
        shit = np.isfinite(sample["t_hit"])
        colour = np.zeros((len(shit), 3), dtype=np.float32)
        idx = np.flatnonzero(shit)
        dirs = sample["dirs"][idx]
        t_hit = sample["t_hit"][idx].astype(np.float64)
        points = sample["origin"][None, :] + dirs * t_hit[:, None]
        normals = sample["primitive_normals"][idx].astype(np.float64)
        # Face the normal towards the ray's origin (all surfaces are one-sided towards rooms).
        dot = np.einsum("ij,ij->i", normals, dirs)
        normals = np.where((dot > 0)[:, None], -normals, normals)
        # Size of a (sub)pixel on the surface: z-depth / focal, stretched at grazing angles.
        cos = np.abs(dot) / np.linalg.norm(dirs, axis=1)
        footprint = t_hit / (K.fx * s) / np.maximum(cos, 0.2)
        tri_s = sample["primitive_ids"][idx].astype(np.int64)
        colour[idx] = shade_hits(points, normals, self.apartment.triangle_material[tri_s], self.apartment, footprint)
        colour = colour.reshape(K.height, s, K.width, s, 3).mean(axis=(1, 3))
        rgb = np.clip(np.round(colour * 255.0), 0, 255).astype(np.uint8)
        return rgb, depth, labels


def write_mesh_ply(apartment: Apartment, path: str | os.PathLike) -> None:
    """The whole scene mesh as PLY (metres, world frame), per-vertex albedo colour and normals."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(apartment.vertices)
    mesh.triangles = o3d.utility.Vector3iVector(apartment.triangles)
    colours = apartment.materials.arrays()["colour_a"]
    vertex_colour = np.zeros((len(apartment.vertices), 3))
    vertex_colour[apartment.triangles.reshape(-1)] = np.repeat(colours[apartment.triangle_material], 3, axis=0)
    mesh.vertex_colors = o3d.utility.Vector3dVector(vertex_colour)
    mesh.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False):
        raise OSError(f"{path}: open3d could not write the mesh")


def _prepare_output(out_dir: Path) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(f"{out_dir}: exists and is not a folder; pick another output folder")
        if any(out_dir.iterdir()) and not (out_dir / CAMERAS_FILE).is_file():
            raise InputError(
                f"{out_dir}: folder is not empty and is not a scene folder; pick an empty or new output folder"
            )


def render_walkthrough(
    apartment: Apartment,
    out_dir: str | os.PathLike,
    n_frames: int = 60,
    width: int = 320,
    height: int = 240,
    fx: float | None = None,
    fy: float | None = None,
    hfov_deg: float = 80.0,
    supersample: int = 1,
    progress: bool = True,
) -> Path:
    """Render ``n_frames`` along the apartment's walk and write the scene folder ``out_dir``.

    Frames are spread evenly along the walk, so fewer frames mean larger steps between them:
    for pycolmap SfM use about 15 frames per room up to 4 rooms (60 for 4 rooms: every frame
    registered on seeds 0-4) and 20 beyond, with the scene's intrinsics given to SfM; the
    labels tagger and the evaluation need no overlap.

    Everything is rendered into a temporary sibling folder that replaces ``out_dir`` at the end
    (an existing scene folder there is replaced; any other non-empty folder is refused), so a
    crash never leaves a half-written scene. Returns ``out_dir``.
    """
    from tqdm import tqdm

    if n_frames < 1:
        raise InputError(f"--frames {n_frames}: render at least one frame")
    if width < 16 or height < 16:
        raise InputError(f"--width/--height {width}x{height}: images must be at least 16x16 pixels")
    out_dir = Path(out_dir)
    _prepare_output(out_dir)
    intrinsics = default_intrinsics(width, height, hfov_deg)
    if fx is not None or fy is not None:
        fx_ = float(fx if fx is not None else fy)
        fy_ = float(fy if fy is not None else fx_)
        intrinsics = Intrinsics(fx_, fy_, width / 2.0, height / 2.0, int(width), int(height))
    poses = walkthrough_poses(apartment, n_frames)
    renderer = Renderer(apartment, intrinsics, supersample=supersample)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; the scene folder gets normal permissions
    try:
        for sub in ("images", "depth", "labels"):
            (tmp / sub).mkdir()
        records = []
        for i in tqdm(range(n_frames), desc="render", unit="frame", disable=not progress, file=None):
            frame_id = f"{i:06d}"
            rgb, depth_m, labels = renderer.render(poses[i])
            depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
            write_rgb_png(tmp / "images" / f"{frame_id}.png", rgb)
            write_uint16_png(tmp / "depth" / f"{frame_id}.png", depth_mm)
            write_uint16_png(tmp / "labels" / f"{frame_id}.png", labels)
            records.append(frame_record(frame_id, poses[i], intrinsics))
        write_cameras_json(tmp, records, depth_scale=1000.0, world_up=(0.0, 0.0, 1.0))
        write_instances_json(tmp, apartment.instances(), apartment.scene_rooms())
        write_mesh_ply(apartment, tmp / MESH_FILE)
        params = {
            "format": "tagmap-procedural-apartment",
            "generator_version": GENERATOR_VERSION,
            "seed": apartment.seed,
            "n_rooms": len(apartment.rooms),
            "rooms": [r.name for r in apartment.rooms],
            "walk_order": [apartment.rooms[i].name for i in apartment.walk_order],
            "n_frames": int(n_frames),
            "width": int(width),
            "height": int(height),
            "fx": intrinsics.fx,
            "fy": intrinsics.fy,
            "hfov_deg": hfov_deg,
            "supersample": int(supersample),
            "camera_height_m": CAMERA_HEIGHT_M,
            "ceiling_height_m": apartment.height,
            "n_triangles": int(len(apartment.triangles)),
            "n_instances": len(apartment.rooms) + len(apartment.furniture),
        }
        (tmp / SCENE_PARAMS_FILE).write_text(json.dumps(params, indent=1) + "\n")
        replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def generate_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    n_rooms: int = 4,
    n_frames: int = 60,
    width: int = 320,
    height: int = 240,
    progress: bool = True,
    **render_options,
) -> Path:
    """``generate_apartment`` + ``render_walkthrough``: one call for the CLI, the demo and tests."""
    apartment = generate_apartment(seed=seed, n_rooms=n_rooms)
    return render_walkthrough(
        apartment, out_dir, n_frames=n_frames, width=width, height=height, progress=progress, **render_options
    )
