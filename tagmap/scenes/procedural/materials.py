"""Materials (texture palettes per surface kind) and the triangle-soup mesh builder."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from tagmap.scenes.procedural.geometry import Box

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
        origin: npt.ArrayLike,
        u: npt.ArrayLike,
        v: npt.ArrayLike,
        normal: npt.ArrayLike,
        instance_id: int,
        material_id: int,
    ) -> None:
        """Rectangle ``origin + s*u + t*v`` (s, t in [0, 1]) whose triangles face ``normal``."""
        o, uu, vv = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
        if np.linalg.norm(uu) < 1e-9 or np.linalg.norm(vv) < 1e-9:
            return
        verts = np.stack([o, o + uu, o + uu + vv, o + vv])
        tris = np.array([[0, 1, 2], [0, 2, 3]])
        if np.dot(np.cross(uu, vv), np.asarray(normal, dtype=np.float64)) < 0:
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
