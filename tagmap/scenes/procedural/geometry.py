"""Boxes and the apartment's fixed dimensions (walls, doors, camera height)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from tagmap.scenes.scene_folder import Box, as_box

__all__ = ["Box", "as_box"]

WALL_THICKNESS_M = 0.1
DOOR_WIDTH_M = 0.9
DOOR_HEIGHT_M = 2.1
CAMERA_HEIGHT_M = 1.5
# ``vary_heights``: drawn per seed (camera) and per door, so a metric-scale estimate cannot lean on
# one fixed value (docs/scene-format.md, "Generated apartments")
CAMERA_HEIGHT_RANGE_M = (1.1, 1.8)
DOOR_HEIGHT_RANGE_M = (1.95, 2.2)
WALL_CLEARANCE_M = 0.9  # the orbit keeps the camera this far from the walls
MAX_ORBIT_M = 0.7  # semi-axes of the look-around orbit (small: overlap between frames)
MIN_ORBIT_SWEEP_RAD = math.pi / 2  # an orbit shorter than this goes the long way round instead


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
