"""Per-viewpoint surface grids: what a camera saw, in at most 256 bytes (issue 13).

A *surface grid* is a coarse, quantised summary of one viewpoint's depth image: the image is cut
into ``cols x rows`` cells and each cell stores one byte per *plane*, a percentile of the valid
depths of its pixels (plane 0 = the minimum, 100 = the maximum, 50 = the median). Surface-aware
voting (``LocalizationOptions.voting = "surface"``, ``tagmap.localization.frusta``) uses it to
vote only the frustum voxels near the observed surface, not the free space in front of it nor
what the surface hides. The depth stage fills it from sensor depth or a mesh raycast
(``DepthOptions.depth_grid``, default ``16x7``: 230 bytes), never from SfM points.

Binary layout (version 1), stored in the optional ``depth_grid`` column of ``viewpoints.parquet``:

    byte 0        format version (1)
    byte 1, 2     cols, rows
    byte 3        number of planes P
    bytes 4..4+P  the percentile of each plane (0..100)
    then          P x rows x cols uint8 codes, plane-major, row-major (row 0 = image top)

A code ``k >= 1`` means depth ``k * STEP_M`` (``STEP_M`` = 0.04 m, so codes reach 10.2 m, the
default far cap); 0 means no valid depth in the cell (a hole). Low percentiles are rounded down
and high ones up (a plane below 50 floors, above 50 ceils, 50 rounds), so the stored band never
shrinks the observed one. Depths beyond 10.2 m saturate at 255.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRID_VERSION = 1
STEP_M = 0.04
MAX_BYTES = 256
HEADER_BYTES = 4
HOLE_RULES = ("frustum", "skip")


def parse_grid_spec(spec: str) -> tuple[int, int, tuple[int, ...]] | None:
    """``"16x7"`` -> (16, 7, (0, 100)); ``"16x12:0"`` -> (16, 12, (0,)); ``"none"`` -> None.

    Raises ValueError (with the fix) when the text is malformed or the grid exceeds 256 bytes
    (4 header bytes + one per plane + cols x rows x planes codes); no numpy used."""
    text = str(spec).strip().lower()
    if text in ("none", "off", ""):
        return None
    cells, _, planes = text.partition(":")
    try:
        cols, rows = (int(x) for x in cells.split("x"))
        percentiles = tuple(int(q) for q in planes.split(",")) if planes else (0, 100)
    except ValueError:
        raise ValueError("must be COLSxROWS (e.g. 16x7), COLSxROWS:P,P (e.g. 16x12:0) or none") from None
    if not (1 <= cols <= 255 and 1 <= rows <= 255) or not percentiles or any(not 0 <= q <= 100 for q in percentiles):
        raise ValueError("cells must be 1..255 each way and percentiles 0..100; pass e.g. 16x7")
    size = HEADER_BYTES + len(percentiles) + cols * rows * len(percentiles)
    if size > MAX_BYTES:
        raise ValueError(f"needs {size} bytes per viewpoint, more than {MAX_BYTES}; pass fewer cells, e.g. 16x7")
    return cols, rows, percentiles


@dataclass(frozen=True)
class GridLayout:
    """Cells across, cells down, and the percentile each plane stores (default 16 x 7 cells,
    minimum and maximum: 4 + 2 + 224 = 230 bytes)."""

    cols: int = 16
    rows: int = 7
    percentiles: tuple[int, ...] = (0, 100)

    def __post_init__(self) -> None:
        object.__setattr__(self, "percentiles", tuple(int(q) for q in self.percentiles))
        if not (1 <= self.cols <= 255 and 1 <= self.rows <= 255):
            raise ValueError(f"grid cols/rows must be in 1..255 (got {self.cols}x{self.rows})")
        if not self.percentiles or any(not 0 <= q <= 100 for q in self.percentiles):
            raise ValueError(f"percentiles must be a non-empty list in 0..100 (got {self.percentiles})")
        if self.nbytes > MAX_BYTES:
            raise ValueError(
                f"a {self.cols}x{self.rows}x{len(self.percentiles)} grid needs {self.nbytes} B > {MAX_BYTES}"
            )

    @property
    def nbytes(self) -> int:
        return HEADER_BYTES + len(self.percentiles) + self.cols * self.rows * len(self.percentiles)

    @classmethod
    def from_spec(cls, spec: str) -> GridLayout | None:
        """``"16x7"`` (min and max planes), ``"16x12:0"`` (planes by percentile) or ``"none"``."""
        parsed = parse_grid_spec(spec)
        return None if parsed is None else cls(*parsed)


def encode_depth_grid(depth_m: np.ndarray, layout: GridLayout = GridLayout()) -> bytes:
    """The surface grid of one depth image (metres along z; 0 / NaN / inf = invalid)."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth image must be 2-D (got shape {d.shape})")
    h, w = d.shape
    valid = np.isfinite(d) & (d > 0)
    # the cell of every pixel (by its centre), rows x cols
    ci = np.minimum((np.arange(w) + 0.5) * layout.cols // w, layout.cols - 1).astype(np.int64)
    ri = np.minimum((np.arange(h) + 0.5) * layout.rows // h, layout.rows - 1).astype(np.int64)
    cell = (ri[:, None] * layout.cols + ci[None, :])[valid]
    vals = d[valid]
    n_cells = layout.cols * layout.rows
    codes = np.zeros((len(layout.percentiles), n_cells), dtype=np.uint8)
    if len(vals):
        order = np.lexsort((vals, cell))
        cell, vals = cell[order], vals[order]
        starts = np.searchsorted(cell, np.arange(n_cells))
        ends = np.searchsorted(cell, np.arange(n_cells), side="right")
        has = ends > starts
        for p, q in enumerate(layout.percentiles):
            # the percentile by linear interpolation within each cell's sorted values
            pos = starts + (ends - starts - 1) * (q / 100.0)
            lo = np.clip(np.floor(pos).astype(np.int64), 0, len(vals) - 1)
            hi = np.clip(np.ceil(pos).astype(np.int64), 0, len(vals) - 1)
            frac = pos - np.floor(pos)
            v = vals[lo] * (1 - frac) + vals[hi] * frac
            x = v / STEP_M
            k = np.floor(x) if q < 50 else (np.ceil(x) if q > 50 else np.round(x))
            k = np.clip(k, 1, 255)
            codes[p, has] = k[has].astype(np.uint8)
    header = bytes([GRID_VERSION, layout.cols, layout.rows, len(layout.percentiles), *layout.percentiles])
    return header + codes.tobytes()


def decode_depth_grid(blob: bytes) -> tuple[GridLayout, np.ndarray]:
    """(layout, depths) with depths (P, rows, cols) float64 metres, NaN where a cell is a hole."""
    b = bytes(blob)
    if len(b) < HEADER_BYTES or b[0] != GRID_VERSION:
        raise ValueError(f"not a version-{GRID_VERSION} surface grid ({len(b)} bytes, first {b[:1]!r})")
    cols, rows, n = b[1], b[2], b[3]
    layout = GridLayout(cols, rows, tuple(b[4 : 4 + n]))
    body = np.frombuffer(b, dtype=np.uint8, offset=HEADER_BYTES + n)
    if body.size != n * rows * cols:
        raise ValueError(f"surface grid body has {body.size} bytes, expected {n * rows * cols}")
    codes = body.reshape(n, rows, cols).astype(np.float64)
    return layout, np.where(codes > 0, codes * STEP_M, np.nan)


def surface_keep(
    cam: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    blob: bytes,
    front_m: float,
    back_m: float,
    holes: str = "frustum",
) -> np.ndarray:
    """Which camera-frame points (n, 3) lie in the surface band of the grid cell they project to.

    A point at depth z in a cell whose planes span [lo, hi] (lowest and highest stored
    percentile) is kept when ``lo - front_m <= z <= hi + back_m``. Points in hole cells are kept
    (``holes="frustum"``: the paper's voting there) or dropped (``"skip"``).
    """
    if holes not in HOLE_RULES:
        raise ValueError(f"holes must be one of {HOLE_RULES} (got {holes!r})")
    layout, g = decode_depth_grid(blob)
    lo, hi = g.min(axis=0), g.max(axis=0)  # a hole is NaN in every plane
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * cam[:, 0] / z + cx
        v = fy * cam[:, 1] / z + cy
    col = np.clip(np.floor(np.nan_to_num(u) * layout.cols / width), 0, layout.cols - 1).astype(np.int64)
    row = np.clip(np.floor(np.nan_to_num(v) * layout.rows / height), 0, layout.rows - 1).astype(np.int64)
    clo, chi = lo[row, col], hi[row, col]
    hole = np.isnan(clo)
    with np.errstate(invalid="ignore"):
        keep = (z >= clo - front_m) & (z <= chi + back_m)
    if holes == "frustum":
        keep |= hole
    return keep & (z > 0)


def farthest_surface(blob: bytes) -> float:
    """The largest stored depth of a grid (NaN when every cell is a hole)."""
    _, g = decode_depth_grid(blob)
    return float(np.nanmax(g)) if np.isfinite(g).any() else float("nan")
