"""Placing furniture in a room: against walls, near the centre, facing a table, on top of another item."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tagmap.scenes.procedural.catalogue import Spec, _parts
from tagmap.scenes.procedural.geometry import WALL_INWARD, Box, _boxes_overlap, _inside_xy, _to_world, _union
from tagmap.scenes.procedural.layout import Door, Room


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
        return not (tall and np.any(_inside_xy(whole, self.walk_xy, 0.3)))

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
