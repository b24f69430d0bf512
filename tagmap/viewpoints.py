"""Viewpoints: where a camera stood, what it could see, and whether it was kept.

Conventions (docs/conventions.md): ``T_world_cam`` is camera-to-world, 4x4, OpenCV camera axes
(x right, y down, z forward), metres; intrinsics are pinhole in COLMAP's pixel convention (the
top-left pixel's centre is (0.5, 0.5)).

``ViewpointTable`` holds many viewpoints column-wise (numpy arrays), which is what localization,
the artifacts and the pose graph use; ``Viewpoint`` is one row, for readers and callers.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

DEFAULT_NEAR_M = 0.2


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at another resolution (same aspect ratio)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))


@dataclass
class Viewpoint:
    viewpoint_id: str
    image_path: str
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    near_m: float = DEFAULT_NEAR_M
    far_m: float = float("nan")
    depth_mean_m: float = float("nan")
    depth_median_m: float = float("nan")
    depth_p80_m: float = float("nan")
    kept: bool = True
    filter_reason: str | None = None
    depth_grid: bytes | None = None  # surface grid (tagmap.surface), None when unknown

    def __post_init__(self) -> None:
        self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64).reshape(4, 4)

    @property
    def camera_center(self) -> np.ndarray:
        return self.T_world_cam[:3, 3].copy()


def look_at(centre, forward, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose of a camera at ``centre`` looking along ``forward`` (OpenCV axes:
    z = forward, x = right, y = down when ``up`` is the world's up)."""
    f = np.asarray(forward, dtype=np.float64)
    f = f / np.linalg.norm(f)
    right = np.cross(f, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("forward is parallel to up: the camera's roll is undefined")
    right /= norm
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, np.cross(f, right), f, centre
    return T


def check_rigid(T: np.ndarray, tol: float = 1e-4) -> str | None:
    """None if ``T`` is a finite rigid 4x4 transform, else a short reason."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return f"pose has shape {T.shape}, expected 4x4"
    if not np.all(np.isfinite(T)):
        return "pose contains NaN or inf"
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1.0) > tol:
        return "pose rotation is not orthonormal with det +1 (non-rigid pose)"
    if np.abs(T[3] - np.array([0, 0, 0, 1.0])).max() > tol:
        return "pose last row is not [0, 0, 0, 1]"
    return None


@dataclass
class ViewpointTable:
    """Column-wise viewpoints. All arrays have length N (poses: N x 4 x 4)."""

    viewpoint_id: np.ndarray  # object (str)
    image_path: np.ndarray  # object (str)
    T_world_cam: np.ndarray  # float64 (N, 4, 4)
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    width: np.ndarray  # int32
    height: np.ndarray  # int32
    near_m: np.ndarray  # float32
    far_m: np.ndarray
    depth_mean_m: np.ndarray
    depth_median_m: np.ndarray
    depth_p80_m: np.ndarray
    kept: np.ndarray  # bool
    filter_reason: np.ndarray  # object (str or None)
    depth_grid: Any = None  # given: a sequence of bytes or None, or None; stored: object ndarray (tagmap.surface)
    _row_of: dict[str, int] = field(init=False, default_factory=dict, repr=False, compare=False)

    FLOAT64 = ("fx", "fy", "cx", "cy")
    INT32 = ("width", "height")
    FLOAT32 = ("near_m", "far_m", "depth_mean_m", "depth_median_m", "depth_p80_m")

    def __post_init__(self) -> None:
        n = len(self.viewpoint_id)
        self.viewpoint_id = np.asarray(self.viewpoint_id, dtype=object)
        self.image_path = np.asarray(self.image_path, dtype=object)
        self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64).reshape(n, 4, 4)
        for name in self.FLOAT64:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(n))
        for name in self.INT32:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.int32).reshape(n))
        for name in self.FLOAT32:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32).reshape(n))
        self.kept = np.asarray(self.kept, dtype=bool).reshape(n)
        self.filter_reason = np.asarray(self.filter_reason, dtype=object).reshape(n)
        grids = np.full(n, None, dtype=object)
        if self.depth_grid is not None:
            given = list(self.depth_grid)
            if len(given) != n:
                raise ValueError(f"depth_grid has {len(given)} entries for {n} viewpoints")
            grids[:] = [None if g is None else bytes(g) for g in given]
        self.depth_grid = grids
        self._row_of = {vid: i for i, vid in enumerate(self.viewpoint_id)}
        if len(self._row_of) != n:
            seen, dup = set(), None
            for vid in self.viewpoint_id:
                if vid in seen:
                    dup = vid
                    break
                seen.add(vid)
            raise ValueError(f"duplicate viewpoint_id {dup!r}")

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_viewpoints(cls, viewpoints: Sequence[Viewpoint]) -> ViewpointTable:
        vps = list(viewpoints)
        n = len(vps)
        return cls(
            viewpoint_id=np.array([v.viewpoint_id for v in vps], dtype=object),
            image_path=np.array([v.image_path for v in vps], dtype=object),
            T_world_cam=np.stack([v.T_world_cam for v in vps]) if n else np.zeros((0, 4, 4)),
            fx=np.array([v.intrinsics.fx for v in vps]),
            fy=np.array([v.intrinsics.fy for v in vps]),
            cx=np.array([v.intrinsics.cx for v in vps]),
            cy=np.array([v.intrinsics.cy for v in vps]),
            width=np.array([v.intrinsics.width for v in vps]),
            height=np.array([v.intrinsics.height for v in vps]),
            near_m=np.array([v.near_m for v in vps]),
            far_m=np.array([v.far_m for v in vps]),
            depth_mean_m=np.array([v.depth_mean_m for v in vps]),
            depth_median_m=np.array([v.depth_median_m for v in vps]),
            depth_p80_m=np.array([v.depth_p80_m for v in vps]),
            kept=np.array([v.kept for v in vps]),
            filter_reason=np.array([v.filter_reason for v in vps], dtype=object),
            depth_grid=[v.depth_grid for v in vps],
        )

    @classmethod
    def empty(cls) -> ViewpointTable:
        return cls.from_viewpoints([])

    # --- access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.viewpoint_id)

    def row_of(self, viewpoint_id: str) -> int:
        try:
            return self._row_of[viewpoint_id]
        except KeyError:
            raise KeyError(f"no viewpoint {viewpoint_id!r} in this map") from None

    def rows_of(self, viewpoint_ids: Iterable[str]) -> np.ndarray:
        return np.fromiter((self.row_of(v) for v in viewpoint_ids), dtype=np.int64)

    def __contains__(self, viewpoint_id: object) -> bool:
        return viewpoint_id in self._row_of

    def __getitem__(self, i: int) -> Viewpoint:
        return Viewpoint(
            viewpoint_id=str(self.viewpoint_id[i]),
            image_path=str(self.image_path[i]),
            T_world_cam=self.T_world_cam[i].copy(),
            intrinsics=Intrinsics(
                float(self.fx[i]),
                float(self.fy[i]),
                float(self.cx[i]),
                float(self.cy[i]),
                int(self.width[i]),
                int(self.height[i]),
            ),
            near_m=float(self.near_m[i]),
            far_m=float(self.far_m[i]),
            depth_mean_m=float(self.depth_mean_m[i]),
            depth_median_m=float(self.depth_median_m[i]),
            depth_p80_m=float(self.depth_p80_m[i]),
            kept=bool(self.kept[i]),
            filter_reason=self.filter_reason[i],
            depth_grid=self.depth_grid[i],
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    @property
    def camera_centers(self) -> np.ndarray:
        return self.T_world_cam[:, :3, 3].copy()

    @property
    def K(self) -> np.ndarray:
        """(N, 3, 3) intrinsic matrices."""
        K = np.zeros((len(self), 3, 3))
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = self.fx, self.fy, self.cx, self.cy, 1.0
        return K

    def select(self, rows: np.ndarray) -> ViewpointTable:
        """A new table of the given rows (indices or boolean mask), in that order."""
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        return ViewpointTable(**{name: getattr(self, name)[rows] for name in COLUMN_ORDER})

    def concat(self, other: ViewpointTable) -> ViewpointTable:
        return ViewpointTable(
            **{name: np.concatenate([getattr(self, name), getattr(other, name)]) for name in COLUMN_ORDER}
        )

    def nbytes(self) -> int:
        """Bytes of the numeric columns plus the bytes of the string (UTF-8) and binary columns."""
        total = 0
        for name in COLUMN_ORDER:
            a = getattr(self, name)
            if a.dtype == object:
                total += sum(
                    len(s.encode()) if isinstance(s, str) else len(s) if isinstance(s, bytes) else 0 for s in a
                )
                total += 4 * len(a)
            else:
                total += a.nbytes
        return total


COLUMN_ORDER = (
    "viewpoint_id",
    "image_path",
    "T_world_cam",
    "fx",
    "fy",
    "cx",
    "cy",
    "width",
    "height",
    "near_m",
    "far_m",
    "depth_mean_m",
    "depth_median_m",
    "depth_p80_m",
    "kept",
    "filter_reason",
    "depth_grid",
)
