"""Keyframes of a sequence: the frames that add views, by pose change and view overlap.

Video-rate captures are redundant: consecutive frames see the same things from almost the same
pose, and every frame costs three forward passes of the tagger (the crop ensemble). A frame is a
**keyframe** unless an earlier keyframe already covers it: a keyframe whose camera centre is
within ``max_translation_m``, whose viewing direction is within ``max_rotation_deg`` and which
sees at least ``min_overlap`` of the frame's view. Frames are visited in capture order; the
first frame is a keyframe. The rule is greedy and deterministic (same frames, same keyframes).

**View overlap** of frame f with keyframe k: the share of f's depth samples (a grid of its depth
image, or the SfM points it observes) that k sees, i.e. that project inside k's image in front of
it and, where k has a depth image, agree with k's depth there (within ``max(5 cm, 10 %)``: a
point hidden behind a surface k saw, or a surface in front of what k saw, is not seen by k).
Frames without depth or points are judged by the pose change alone.

**Sequences** (docs/pipeline.md "Keyframes"): a reader that gives poses or timestamps (7-Scenes,
TUM, NYU, ScanNet, Replica, Stray Scanner, the label-carrying scene folder, or any reader that sets
``extra["sequence"]``), or an image folder / model whose file names sort as a video (one prefix,
one suffix, a running number). Unordered photo sets are never thinned unless asked.

The pipeline's ``keyframes`` stage and the evaluation's map builder
(``tagmap.evaluation.mapping``) both use :func:`select_keyframes`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tagmap.viewpoints import Intrinsics

# readers whose frames come from a tracked capture (poses or timestamps per frame)
SEQUENCE_FORMATS = ("7scenes", "tum", "nyu", "scannet", "replica", "stray", "scene_folder")
DEPTH_GRID = (40, 30)  # depth samples per frame (columns, rows)
NEAR_M = 0.1  # points closer to a camera than this are not seen by it
DEPTH_TOLERANCE_M = 0.05  # depth agreement: max(5 cm, 10 % of the depth)
DEPTH_TOLERANCE_REL = 0.10
EPS_M = 1e-6  # limits are inclusive: 0.1 + 0.2 is within 0.3 m


@dataclass(frozen=True)
class KeyframeRule:
    """When a frame is covered by an earlier keyframe (all three must hold for that keyframe)."""

    max_translation_m: float = 0.3
    max_rotation_deg: float = 20.0
    min_overlap: float = 0.8

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in vars(self).items()}


@dataclass
class FrameView:
    """What the selector knows of one frame: its pose, intrinsics and depth samples.

    depth: a small depth image (metres, 0 = unknown) of the frame's view at ``intrinsics`` scaled
    to its size; or points: (M, 3) camera-frame points it observes (SfM); or neither.
    """

    frame_id: str
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    depth: np.ndarray | None = None
    points: np.ndarray | None = None

    def camera_points(self) -> np.ndarray:
        """(M, 3) camera-frame points of the frame's depth samples (or its SfM points)."""
        if self.depth is not None:
            h, w = self.depth.shape
            k = self.intrinsics.scaled(w, h)
            v, u = np.nonzero(self.depth > 0)
            z = self.depth[v, u].astype(np.float64)
            x = (u + 0.5 - k.cx) / k.fx * z
            y = (v + 0.5 - k.cy) / k.fy * z
            return np.stack([x, y, z], axis=1)
        if self.points is not None:
            return np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        return np.zeros((0, 3))


@dataclass
class KeyframeSelection:
    """Per frame (in the order given): keyframe or not, why, and the overlap that decided."""

    frame_ids: list[str]
    keyframe: np.ndarray  # bool
    reason: list[str]  # keyframes: first | translation | rotation | overlap | no overlap known; else covered
    covered_by: list[str | None]  # the keyframe covering a dropped frame
    overlap: np.ndarray  # float: overlap with the covering (or nearest) keyframe; NaN when unknown
    rule: KeyframeRule = field(default_factory=KeyframeRule)

    @property
    def keyframe_ids(self) -> list[str]:
        return [f for f, k in zip(self.frame_ids, self.keyframe, strict=True) if k]

    @property
    def n_keyframes(self) -> int:
        return int(self.keyframe.sum())

    def dropped(self) -> list[dict[str, Any]]:
        return [
            {"frame_id": f, "covered_by": c, "overlap": None if not math.isfinite(o) else round(float(o), 4)}
            for f, k, c, o in zip(self.frame_ids, self.keyframe, self.covered_by, self.overlap, strict=True)
            if not k
        ]

    def reasons(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for r, k in zip(self.reason, self.keyframe, strict=True):
            if k:
                counts[r] = counts.get(r, 0) + 1
        return counts


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle of the rotation taking camera a's axes to camera b's (degrees)."""
    c = (np.trace(np.asarray(R_a)[:3, :3].T @ np.asarray(R_b)[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def seen_fraction(world_points: np.ndarray, key: FrameView) -> float:
    """Share of ``world_points`` that keyframe ``key`` sees (in front, inside its image and, when
    it has a depth image, agreeing with its depth there)."""
    if len(world_points) == 0:
        return float("nan")
    T_cam_world = np.linalg.inv(np.asarray(key.T_world_cam, dtype=np.float64))
    p = world_points @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p[:, 2]
    front = z > NEAR_M
    if key.depth is not None:
        h, w = key.depth.shape
        k = key.intrinsics.scaled(w, h)
    else:
        w, h, k = key.intrinsics.width, key.intrinsics.height, key.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(front, k.fx * p[:, 0] / z + k.cx, -1.0)
        v = np.where(front, k.fy * p[:, 1] / z + k.cy, -1.0)
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if key.depth is None:
        return float(inside.mean())
    ui = np.clip(np.floor(u[inside]).astype(np.int64), 0, w - 1)
    vi = np.clip(np.floor(v[inside]).astype(np.int64), 0, h - 1)
    d = key.depth[vi, ui]
    zi = z[inside]
    agree = (d > 0) & (np.abs(zi - d) <= np.maximum(DEPTH_TOLERANCE_M, DEPTH_TOLERANCE_REL * zi))
    return float(agree.sum() / len(world_points))


def select_keyframes(frames: Sequence[FrameView], rule: KeyframeRule | None = None) -> KeyframeSelection:
    """Keyframes of ``frames`` (capture order): see the module docstring."""
    rule = rule or KeyframeRule()
    n = len(frames)
    is_key = np.zeros(n, dtype=bool)
    reason: list[str] = [""] * n
    covered_by: list[str | None] = [None] * n
    overlap = np.full(n, np.nan)
    keys: list[int] = []
    centres = np.zeros((0, 3))
    max_cos = math.cos(math.radians(rule.max_rotation_deg))
    for i, f in enumerate(frames):
        T = np.asarray(f.T_world_cam, dtype=np.float64)
        if not keys:
            is_key[i], reason[i] = True, "first"
            keys.append(i)
            centres = T[None, :3, 3]
            continue
        dist = np.linalg.norm(centres - T[:3, 3], axis=1)
        axes = np.stack([np.asarray(frames[k].T_world_cam)[:3, 2] for k in keys])
        close = np.flatnonzero((dist <= rule.max_translation_m + EPS_M) & (axes @ T[:3, 2] >= max_cos - 1e-9))
        near = [
            int(j) for j in close if rotation_angle_deg(frames[keys[j]].T_world_cam, T) <= rule.max_rotation_deg + 1e-6
        ]
        if not near:
            last = frames[keys[-1]].T_world_cam
            far = np.linalg.norm(np.asarray(last)[:3, 3] - T[:3, 3]) > rule.max_translation_m + EPS_M
            reason[i] = "translation" if far else "rotation"
        else:
            points = f.camera_points()
            world = points @ T[:3, :3].T + T[:3, 3] if len(points) else points
            reason[i] = "overlap" if len(world) else ""
            for j in sorted(near, key=lambda j: dist[j]):  # nearest first
                k = keys[j]
                share = seen_fraction(world, frames[k]) if len(world) else float("nan")
                if not math.isfinite(share) or share >= rule.min_overlap:
                    covered_by[i], overlap[i] = frames[k].frame_id, share
                    break
                if not math.isfinite(overlap[i]) or share > overlap[i]:
                    overlap[i] = share
        if covered_by[i] is None:
            is_key[i] = True
            reason[i] = reason[i] or "no overlap known"
            keys.append(i)
            centres = np.vstack([centres, T[None, :3, 3]])
        else:
            reason[i] = "covered"
    ids = [f.frame_id for f in frames]
    return KeyframeSelection(ids, is_key, reason, covered_by, overlap, rule)


def depth_samples(depth_m: np.ndarray, grid: tuple[int, int] = DEPTH_GRID) -> np.ndarray:
    """A ``grid`` (columns, rows) depth image of ``depth_m``: the pixel at each cell's centre
    (nearest neighbour, so no depth edge is blurred into a surface that is not there)."""
    h, w = depth_m.shape
    cols, rows = grid
    us = ((np.arange(cols) + 0.5) * w / cols).astype(np.int64)
    vs = ((np.arange(rows) + 0.5) * h / rows).astype(np.int64)
    out = np.asarray(depth_m, dtype=np.float32)[np.ix_(vs, us)].copy()
    out[~np.isfinite(out)] = 0.0
    return out


# --- sequences ------------------------------------------------------------------------------------
_NUMBERED = re.compile(r"^(?P<prefix>.*?)(?P<number>\d+)(?P<suffix>\D*)$")


def names_sort_as_video(names: Sequence[str], min_frames: int = 3) -> bool:
    """True when the file names are one prefix, a running number and one suffix, the number
    growing by one constant step (``frame_00001.jpg``, ``frame_00002.jpg`` ...; every 5th frame:
    ``000000.png``, ``000005.png`` ...). A photo set with gaps in its numbering is not a video."""
    if len(names) < min_frames:
        return False
    parts = [_NUMBERED.match(str(n).rsplit("/", 1)[-1]) for n in names]
    if any(p is None for p in parts):
        return False
    prefixes = {p["prefix"] for p in parts if p is not None}
    suffixes = {p["suffix"].lower() for p in parts if p is not None}
    if len(prefixes) != 1 or len(suffixes) != 1:
        return False
    numbers = [int(p["number"]) for p in parts if p is not None]
    steps = {b - a for a, b in zip(numbers, numbers[1:])}
    return len(steps) == 1 and steps.pop() > 0  # frames of a video: one running number, one step


def sequence_kind(frames) -> tuple[bool, str]:
    """Whether a ``FrameTable`` is a sequence (keyframes on under ``auto``), and why (for the
    manifest): its reader gives poses or timestamps, or its file names sort as a video."""
    fmt = str(getattr(frames, "source_format", "unknown"))
    extra = getattr(frames, "extra", {}) or {}
    if isinstance(extra.get("sequence"), bool):
        return bool(extra["sequence"]), f"the {fmt} reader says so"
    if fmt in SEQUENCE_FORMATS:
        return True, f"{fmt}: a tracked capture (poses or timestamps per frame)"
    names = [str(f.image_path).replace("\\", "/") for f in frames]
    if names_sort_as_video(names):
        return True, f"{fmt}: file names sort as a video"
    return False, f"{fmt}: an unordered photo set (file names do not sort as a video)"
