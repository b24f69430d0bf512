"""The frustum index: every viewpoint's frustum voxels, computed at once, as one CSR array.

The grid engine (``tagmap.localization.fast``, issue 12) votes with this index, its state.
Each viewpoint's voxels are those of the reference's per-viewpoint rasteriser
(``tests/localization_reference.py``), found for many viewpoints at once with the *same
floating-point operations per cell*, so the sets are the same bit for bit
(``tests/test_fast_localization.py`` checks it voxel for voxel, lattice-aligned poses included).
Surface-aware voting (``voting="surface"``) ends a viewpoint's frustum where ``frusta.surface_far``
says and keeps the voxels of ``frusta.surface_mask`` (applied per viewpoint to its sorted voxels,
as the reference does). They are stored as sorted *global linear cell ids*
``((i - grid_lo[0]) * shape[1] + (j - grid_lo[1])) * shape[2] + (k - grid_lo[2])`` over the box
of all indexed frusta (int32 when it has fewer than 2^31 cells), 4 bytes per (viewpoint, voxel).

How: (a) the corners of all frusta and their cell boxes ``lo..hi`` with batched ``np.matmul``
(bitwise equal to the per-view ``corners_cam @ R.T + t`` on this numpy; the elementwise formula
is not); (b) viewpoints sorted by box shape and grouped so that a group padded to its largest
shape has at most 2^15 cells (temporaries stay in cache); (c) per group, camera coordinates of
all cell centres as ``((Rt0 ci + Rt1 cj) + Rt2 ck) + offset`` and the depth and pixel tests of the
reference, padding cells masked out; (d) ``np.nonzero`` gives cells sorted by view then (i, j, k).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from tagmap.localization.frusta import (
    effective_planes,
    frustum_voxel_estimate,
    surface_far,
    surface_mask,
    too_many_voxels,
)
from tagmap.localization.options import VotingOptions
from tagmap.viewpoints import ViewpointTable

# Cells tested at once when rasterising frusta: small enough that the temporaries stay in cache
# (measured: 2^15 cells 0.089 s per 1000 views, 2^18 0.14 s, 2^21 0.8 s).
_CHUNK_CELLS = 1 << 15


@dataclass(frozen=True)
class FrustumBatch:
    """n viewing frusta: per viewpoint its pose ``T`` (n, 4, 4) camera to world, its pinhole camera
    (``fx``, ``fy``, ``cx``, ``cy``, ``width``, ``height``: (n,)) and the depths its frustum spans
    (``near``, ``far``: (n,))."""

    T: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    width: np.ndarray
    height: np.ndarray
    near: np.ndarray
    far: np.ndarray


def frustum_cell_bounds(frusta: FrustumBatch, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per viewpoint the cell range ``lo..hi`` (n, 3) int64 of its corner bounding box and whether
    it has cells at all (far > near and hi >= lo). Batched, bitwise the arithmetic of
    the reference's per-viewpoint rasteriser (``np.matmul`` on stacks gives the same bits as on one matrix)."""
    T, fx, fy, cx, cy, near, far = frusta.T, frusta.fx, frusta.fy, frusta.cx, frusta.cy, frusta.near, frusta.far
    n = len(T)
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    w = np.asarray(frusta.width).astype(np.float64)
    h = np.asarray(frusta.height).astype(np.float64)
    zeros = np.zeros(n)
    px = np.stack([zeros, w, zeros, w], axis=1)  # (n, 4) pixel corners (0,0) (w,0) (0,h) (w,h)
    py = np.stack([zeros, zeros, h, h], axis=1)
    rays = np.stack([(px - cx[:, None]) / fx[:, None], (py - cy[:, None]) / fy[:, None], np.ones((n, 4))], axis=2)
    corners_cam = np.concatenate([rays * near[:, None, None], rays * far[:, None, None]], axis=1)  # (n, 8, 3)
    corners = np.matmul(corners_cam, np.transpose(R, (0, 2, 1))) + t[:, None, :]
    lo = np.ceil(corners.min(axis=1) / s - 0.5).astype(np.int64)
    hi = np.floor(corners.max(axis=1) / s - 0.5).astype(np.int64)
    valid = (far > near) & np.all(hi >= lo, axis=1)
    return lo, hi, valid


def frustum_cells(
    frusta: FrustumBatch,
    s: float,
    lo: np.ndarray,
    hi: np.ndarray,
    valid: np.ndarray,
    chunk_cells: int = _CHUNK_CELLS,
    grid_lo: np.ndarray | None = None,
    shape: np.ndarray | None = None,
    lin_dtype=np.int64,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield ``(views, counts, vlo, vhi, cells)`` for groups of viewpoints: the viewpoints (indices)
    with at least one voxel, their voxel counts and voxel boxes (global ijk), and their voxels
    concatenated view by view, each view's sorted by (i, j, k): ``ijk`` (m, 3) int64, or linear ids
    ``((i - grid_lo[0]) * shape[1] + (j - grid_lo[1])) * shape[2] + (k - grid_lo[2])`` when
    ``grid_lo`` and ``shape`` are given.

    Same test and same floating-point operations per cell as the reference's ``frustum_voxel_ijk``
    (``X_cam = ((Rt0 ci + Rt1 cj) + Rt2 ck) + offset``, then the depth and pixel tests), run for
    many viewpoints at once: viewpoints are sorted by bounding-box shape and each group is padded
    to its largest shape (padding cells are masked out, never tested as inside).
    """
    T, fx, fy, cx, cy, near, far = frusta.T, frusta.fx, frusta.fy, frusta.cx, frusta.cy, frusta.near, frusta.far
    s = float(s)
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    offset = np.matmul(-Rt, T[:, :3, 3][:, :, None])[:, :, 0]
    dims = hi - lo + 1
    todo = np.flatnonzero(valid)
    if len(todo) == 0:
        return
    order = todo[np.lexsort((dims[todo, 2], dims[todo, 1], dims[todo, 0]))]
    w = np.asarray(frusta.width).astype(np.float64)
    h = np.asarray(frusta.height).astype(np.float64)
    a = 0
    while a < len(order):
        # grow the group while its padded volume stays within the budget
        b = a + 1
        mx = dims[order[a]].copy()
        while b < len(order):
            m2 = np.maximum(mx, dims[order[b]])
            if (b + 1 - a) * int(np.prod(m2)) > chunk_cells:
                break
            mx = m2
            b += 1
        g = order[a:b]
        a = b
        mi, mj, mk = (int(x) for x in mx)
        ci = (lo[g, 0][:, None] + np.arange(mi)[None, :] + 0.5) * s  # (G, mi)
        cj = (lo[g, 1][:, None] + np.arange(mj)[None, :] + 0.5) * s
        ck = (lo[g, 2][:, None] + np.arange(mk)[None, :] + 0.5) * s
        cam = []
        for r in range(3):
            p = Rt[g, r, 0][:, None] * ci  # (G, mi)
            q = Rt[g, r, 1][:, None] * cj
            u = Rt[g, r, 2][:, None] * ck
            x = (p[:, :, None, None] + q[:, None, :, None]) + u[:, None, None, :]
            x += offset[g, r][:, None, None, None]
            cam.append(x)
        x, y, z = cam
        nr = near[g][:, None, None, None]
        fr = far[g][:, None, None, None]
        inside = (z >= nr) & (z <= fr)
        uu = fx[g][:, None, None, None] * x + cx[g][:, None, None, None] * z
        inside &= (uu >= 0) & (uu <= w[g][:, None, None, None] * z)
        vv = fy[g][:, None, None, None] * y + cy[g][:, None, None, None] * z
        inside &= (vv >= 0) & (vv <= h[g][:, None, None, None] * z)
        del x, y, z, uu, vv, cam
        # padding cells (beyond a view's own box) are never inside
        dg = dims[g]
        inside &= (np.arange(mi)[None, :] < dg[:, 0:1])[:, :, None, None]
        inside &= (np.arange(mj)[None, :] < dg[:, 1:2])[:, None, :, None]
        inside &= (np.arange(mk)[None, :] < dg[:, 2:3])[:, None, None, :]
        gv, ii, jj, kk = np.nonzero(inside)
        if len(gv) == 0:
            continue
        starts = np.flatnonzero(np.r_[True, gv[1:] != gv[:-1]])
        views = g[gv[starts]]
        counts = np.diff(np.r_[starts, len(gv)])
        rep = np.repeat(views, counts)
        ii += lo[rep, 0]
        jj += lo[rep, 1]
        kk += lo[rep, 2]
        vlo = np.stack([ii[starts], np.minimum.reduceat(jj, starts), np.minimum.reduceat(kk, starts)], axis=1)
        vhi = np.stack(
            [ii[np.r_[starts[1:], len(ii)] - 1], np.maximum.reduceat(jj, starts), np.maximum.reduceat(kk, starts)],
            axis=1,
        )
        if grid_lo is None:
            yield views, counts, vlo, vhi, np.stack([ii, jj, kk], axis=1)
        else:
            assert shape is not None
            lin = ((ii - grid_lo[0]) * shape[1] + (jj - grid_lo[1])) * shape[2] + (kk - grid_lo[2])
            yield views, counts, vlo, vhi, lin.astype(lin_dtype)


@dataclass
class FrustumIndex:
    """Frustum voxels of viewpoints, computed once and shared by every tag (and every query).

    ``lin[offsets[p]:offsets[p+1]]`` are the sorted global linear cell ids of the viewpoint at
    position ``p`` (map row ``rows[p]``); ``pos_of_row[row]`` gives ``p`` (-1: not indexed). A cell
    id is ``((i - grid_lo[0]) * shape[1] + (j - grid_lo[1])) * shape[2] + (k - grid_lo[2])``.
    ``vlo``/``vhi`` are each viewpoint's voxel bounding box (global ijk; empty frusta: vlo > vhi).
    Viewpoints whose frustum would need more than ``max_frustum_voxels`` are not rasterised;
    ``oversize`` marks them and a query that uses one raises the reference's error. ``frusta_key``:
    the voting settings the voxels were computed for (``VotingOptions.frusta_key``).
    """

    voxel_size_m: float
    frusta_key: tuple
    max_frustum_voxels: int
    grid_lo: np.ndarray
    shape: np.ndarray
    rows: np.ndarray
    pos_of_row: np.ndarray
    offsets: np.ndarray
    lin: np.ndarray
    vlo: np.ndarray
    vhi: np.ndarray
    need: np.ndarray
    oversize: np.ndarray
    far: np.ndarray
    _seen: dict[bytes, np.ndarray] = field(default_factory=dict, repr=False)

    @classmethod
    def build(
        cls, viewpoints: ViewpointTable, rows: Iterable[int], voting: VotingOptions, progress: bool = False
    ) -> FrustumIndex:
        rows = np.unique(np.asarray(list(rows) if not isinstance(rows, np.ndarray) else rows, dtype=np.int64))
        s = float(voting.voxel_size_m)
        near_all, far_all = effective_planes(viewpoints, voting.far_cap_m)
        near, far = near_all[rows], far_all[rows]
        fx, fy = viewpoints.fx[rows], viewpoints.fy[rows]
        cx, cy = viewpoints.cx[rows], viewpoints.cy[rows]
        width, height = viewpoints.width[rows], viewpoints.height[rows]
        need = frustum_voxel_estimate(fx, fy, width, height, near, far, s)
        oversize = need > voting.max_frustum_voxels
        T = viewpoints.T_world_cam[rows]
        ends = surface_far(viewpoints, rows, far, voting)  # far, or behind the farthest seen surface
        frusta = FrustumBatch(T, fx, fy, cx, cy, width, height, near, ends)
        lo, hi, valid = frustum_cell_bounds(frusta, s)
        valid &= ~oversize
        n = len(rows)
        if valid.any():
            glo = lo[valid].min(axis=0)
            shape = hi[valid].max(axis=0) - glo + 1
        else:
            glo = np.zeros(3, dtype=np.int64)
            shape = np.ones(3, dtype=np.int64)
        cells = int(np.prod(shape))
        lin_dtype = np.int32 if cells < 2**31 else np.int64
        counts = np.zeros(n, dtype=np.int64)
        vlo = np.full((n, 3), np.iinfo(np.int64).max, dtype=np.int64)
        vhi = np.full((n, 3), np.iinfo(np.int64).min, dtype=np.int64)
        parts = []
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=int(valid.sum()), desc="frustum voxels", unit="view", file=sys.stderr)
        cells_iter = frustum_cells(
            frusta,
            s,
            lo,
            hi,
            valid,
            grid_lo=glo,
            shape=shape,
            lin_dtype=lin_dtype,
        )
        for views, c, lo_v, hi_v, lin in cells_iter:
            counts[views] = c
            vlo[views] = lo_v
            vhi[views] = hi_v
            parts.append((views, c, lin))
            if bar is not None:
                bar.update(len(views))
        if bar is not None:
            bar.close()
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        lin_all = np.empty(int(offsets[-1]), dtype=lin_dtype)
        while parts:  # each group's views in their final places (one vectorised copy per group)
            views, c, lin = parts.pop()
            first = np.cumsum(c) - c
            lin_all[np.repeat(offsets[views] - first, c) + np.arange(len(lin))] = lin
        pos_of_row = np.full(len(viewpoints), -1, dtype=np.int64)
        pos_of_row[rows] = np.arange(n)
        index = cls(
            s,
            voting.frusta_key(),
            int(voting.max_frustum_voxels),
            glo,
            shape,
            rows,
            pos_of_row,
            offsets,
            lin_all,
            vlo,
            vhi,
            need,
            oversize,
            far,
        )
        if voting.voting == "surface":
            index._keep_surface_bands(viewpoints, voting)
        return index

    def _keep_surface_bands(self, viewpoints: ViewpointTable, voting: VotingOptions) -> None:
        """Surface-aware voting: each viewpoint with a surface grid keeps the voxels of its band."""
        segments, changed = [], False
        counts = np.diff(self.offsets)
        for p, r in enumerate(self.rows.tolist()):
            seg = self.lin[self.offsets[p] : self.offsets[p + 1]]
            ijk = self.ijk_of(seg)
            keep = surface_mask(viewpoints, r, ijk, voting)
            if keep is not None:
                seg, ijk, changed = seg[keep], ijk[keep], True
                counts[p] = len(seg)
                if len(seg):
                    self.vlo[p], self.vhi[p] = ijk.min(axis=0), ijk.max(axis=0)
                else:
                    self.vlo[p], self.vhi[p] = np.iinfo(np.int64).max, np.iinfo(np.int64).min
            segments.append(seg)
        if changed:
            self.offsets = np.zeros(len(self.rows) + 1, dtype=np.int64)
            np.cumsum(counts, out=self.offsets[1:])
            self.lin = np.concatenate(segments) if segments else self.lin[:0]

    @classmethod
    def from_cells(
        cls, n_viewpoints: int, cells_of_row: dict[int, np.ndarray], voxel_size_m: float = 0.2
    ) -> FrustumIndex:
        """An index of hand-made frusta: viewpoint row -> its voxels (m, 3; a voxel listed twice gets
        two votes from that viewpoint) (tests build vote fields with known answers this way); the
        voting key is the default options' at ``voxel_size_m``."""
        rows = np.array(sorted(cells_of_row), dtype=np.int64)
        ijk = []
        for r in rows:
            c = np.asarray(cells_of_row[int(r)], dtype=np.int64).reshape(-1, 3)
            ijk.append(c[np.lexsort((c[:, 2], c[:, 1], c[:, 0]))])
        every = np.concatenate(ijk) if ijk else np.zeros((0, 3), dtype=np.int64)
        glo = every.min(axis=0) if len(every) else np.zeros(3, dtype=np.int64)
        shape = every.max(axis=0) - glo + 1 if len(every) else np.ones(3, dtype=np.int64)
        lens = np.array([len(c) for c in ijk], dtype=np.int64)
        offsets = np.zeros(len(rows) + 1, dtype=np.int64)
        np.cumsum(lens, out=offsets[1:])
        rel = every - glo
        lin = ((rel[:, 0] * shape[1] + rel[:, 1]) * shape[2] + rel[:, 2]).astype(np.int64)
        big, small = np.iinfo(np.int64).max, np.iinfo(np.int64).min
        vlo = np.array([c.min(axis=0) if len(c) else [big] * 3 for c in ijk], dtype=np.int64).reshape(-1, 3)
        vhi = np.array([c.max(axis=0) if len(c) else [small] * 3 for c in ijk], dtype=np.int64).reshape(-1, 3)
        pos_of_row = np.full(n_viewpoints, -1, dtype=np.int64)
        pos_of_row[rows] = np.arange(len(rows))
        voting = VotingOptions(voxel_size_m=voxel_size_m)
        zeros = np.zeros(len(rows))
        return cls(
            float(voxel_size_m),
            voting.frusta_key(),
            voting.max_frustum_voxels,
            glo,
            shape,
            rows,
            pos_of_row,
            offsets,
            lin,
            vlo,
            vhi,
            zeros,
            zeros.astype(bool),
            zeros,
        )

    def matches(self, voting: VotingOptions) -> bool:
        """Whether this index serves ``voting`` (the settings that decide each viewpoint's voxels)."""
        return self.frusta_key == voting.frusta_key()

    def serves(self, viewpoints: ViewpointTable, rows: np.ndarray, voting: VotingOptions) -> bool:
        """Whether this index holds ``rows`` of ``viewpoints`` for ``voting``."""
        if not self.matches(voting) or len(self.pos_of_row) != len(viewpoints):
            return False
        return not len(rows) or bool(np.all(self.pos_of_row[np.asarray(rows, dtype=np.int64)] >= 0))

    def seen_counts(self, views: np.ndarray, ijk: np.ndarray) -> np.ndarray:
        """Per voxel ``ijk`` (n, 3), how many of the viewpoints ``views`` (rows) vote it (the ratio
        score's ``seen``); the counts over ``views`` are made once and kept."""
        key = np.asarray(views, dtype=np.int64).tobytes()
        if key not in self._seen:
            ids, _ = gather_segments(self.lin, self.offsets, self.positions(views))
            cells = int(np.prod(self.shape))
            if cells <= max(1 << 24, 4 * len(ids)):  # dense: one bincount over the index's box
                self._seen.clear()
                self._seen[key] = np.bincount(ids, minlength=cells).astype(np.int64)
            else:  # sparse: sorted ids and their counts
                self._seen.clear()
                self._seen[key] = np.stack(np.unique(ids, return_counts=True)).astype(np.int64)
        table = self._seen[key]
        rel = np.asarray(ijk, dtype=np.int64) - self.grid_lo
        lin = (rel[:, 0] * self.shape[1] + rel[:, 1]) * self.shape[2] + rel[:, 2]
        if table.ndim == 1:
            return table[lin]
        at = np.minimum(np.searchsorted(table[0], lin), table.shape[1] - 1)
        return np.where(table[0][at] == lin, table[1][at], 0)

    def positions(self, rows: np.ndarray) -> np.ndarray:
        pos = self.pos_of_row[np.asarray(rows, dtype=np.int64)]
        if np.any(pos < 0):
            raise KeyError("viewpoint rows not in the frustum index")
        return pos

    def check_sizes(self, viewpoints: ViewpointTable, rows: np.ndarray) -> None:
        """Raise the refusal (``frusta.too_many_voxels``, the reference's too) when one of ``rows`` (sorted,
        unique) needs too many voxels."""
        pos = self.positions(rows)
        too_big = np.flatnonzero(self.oversize[pos])
        if len(too_big):
            p = pos[too_big[0]]
            raise too_many_voxels(
                viewpoints.viewpoint_id[self.rows[p]],
                len(too_big) - 1,
                self.far[p],
                self.need[p],
                self.voxel_size_m,
                self.max_frustum_voxels,
            )

    def ijk_of(self, lin: np.ndarray) -> np.ndarray:
        """(n, 3) global voxel indices of linear cell ids."""
        lin = np.asarray(lin, dtype=np.int64)
        k = lin % self.shape[2]
        ij = lin // self.shape[2]
        return np.stack([ij // self.shape[1], ij % self.shape[1], k], axis=1) + self.grid_lo

    def nbytes(self) -> int:
        return sum(
            a.nbytes
            for a in (self.rows, self.pos_of_row, self.offsets, self.lin, self.vlo, self.vhi, self.need, self.far)
        )


def gather_segments(values: np.ndarray, offsets: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate ``values[offsets[p]:offsets[p+1]]`` for ``p`` in ``pos`` (in that order), and
    each segment's length. One ``np.concatenate`` over views of the flat array (C speed)."""
    a, b = offsets[pos], offsets[pos + 1]
    lens = b - a
    if len(pos) == 1:
        return values[a[0] : b[0]], lens
    if len(pos) == 0:
        return values[:0], lens
    return np.concatenate([values[i:j] for i, j in zip(a.tolist(), b.tolist())]), lens
