"""The furniture catalogue: per room class the items (RAM tag names), their sizes, placements and shapes."""

from __future__ import annotations

from dataclasses import dataclass

from tagmap.scenes.procedural.geometry import Box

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
    on_top: tuple[Spec, ...] = ()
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
    parts: list[tuple[Box, str]]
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
