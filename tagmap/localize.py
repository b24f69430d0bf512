"""3D localization of tags by frustum voting on one global voxel grid (paper, section 3.2).

For a tag, every kept viewpoint that saw it votes for the voxels whose centres lie inside its
viewing frustum (full pinhole intrinsics, principal point included, between ``near_m`` and
``min(far_m, far_cap_m)``). For each normalized vote level the voxels with
``votes >= max(1, ceil(level * max_votes))`` are clustered with DBSCAN; each cluster gives an
axis-aligned box (the extent of its voxel centres, padded by half a voxel only on axes of zero
extent). A proposal whose box contains the box of a proposal of a higher level is removed (equal
boxes count as containing; the higher level survives). Proposal ids are ``f"{tag}#{k}"``, ``k``
ranked by votes desc, (score desc when weighting,) n_voxels desc, then (xmin, ymin, zmin).

The grid is global and anchored at the world origin: voxel ``(i, j, k)`` has its centre at
``((i, j, k) + 0.5) * voxel_size_m``. So the result of a tag does not depend on which other tags
or viewpoints were localized with it, and ``localize_tag`` equals the tag's rows of
``localize_all``.

Speed: each viewpoint's frustum voxels are computed once (cells of the frustum's bounding box,
tested vectorised) and shared by every tag it saw; a tag's votes are then ``np.unique`` over the
concatenated voxel ids of its viewpoints. DBSCAN runs as an exact grid equivalent of
scikit-learn's (``grid_dbscan``; the tests prove it gives the same labels, in the same order).
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass, field
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tagmap import artifacts
from tagmap.errors import TagmapError
from tagmap.tag_map import TagMap
from tagmap.viewpoints import DEFAULT_NEAR_M, ViewpointTable

# Voxel keys pack (i + BIAS, j + BIAS, k + BIAS) into 21 bits each of one int64.
_BITS = 21
_BIAS = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
# Relative tolerance of "distance <= eps" on the integer grid (voxel-centre distances are exact
# multiples of the voxel size; this keeps eps = 2 voxels from flipping on float rounding).
_EPS_RTOL = 1e-9
# Cells tested at once when enumerating a frustum's bounding box (bounds temporary memory).
_CHUNK_CELLS = 1 << 20
# Largest dense lookup grid grid_dbscan allocates; beyond it, sorted-key lookup is used.
_DENSE_CELLS = 1 << 23
# A tag's votes are counted with bincount over all voxels when it has more than 1/ratio of
# their number of votes, else by sorting its votes (np.unique); both give the same result.
_BINCOUNT_RATIO = 8


@dataclass(frozen=True)
class LocalizationParams:
    """Every parameter of localization (written to the manifest via ``to_dict``).

    voxel_size_m:        edge of the global voxel grid's cells.
    levels:              normalized vote levels in [0, 1); each is clustered separately.
    dbscan_eps_m:        DBSCAN neighbourhood radius (distance <= eps counts).
    dbscan_min_samples:  DBSCAN core-point threshold, the point itself included.
    far_cap_m:           a frustum ends at min(far_m, far_cap_m); far_m NaN -> far_cap_m.
    max_frustum_voxels:  refuse (TagmapError) a frustum whose volume needs more voxels than this.
    weight_by_confidence: levels on confidence-weighted votes (unknown confidence = 1); the
                         cluster's weighted maximum goes in ``score``; ``votes`` stays unweighted.
    top_k:               use only the K most confident kept viewpoints of a tag (None = all).
    """

    voxel_size_m: float = 0.2
    levels: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75)
    dbscan_eps_m: float = 0.4
    dbscan_min_samples: int = 5
    far_cap_m: float = 10.0
    max_frustum_voxels: int = 2_000_000
    weight_by_confidence: bool = False
    top_k: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", tuple(float(x) for x in self.levels))
        problems = []
        if not (math.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            problems.append(f"voxel_size_m must be > 0 (got {self.voxel_size_m})")
        if not self.levels or any(not (0.0 <= x < 1.0) for x in self.levels):
            problems.append(f"levels must be a non-empty list of numbers in [0, 1) (got {list(self.levels)})")
        if not (self.dbscan_eps_m > 0):
            problems.append(f"dbscan_eps_m must be > 0 (got {self.dbscan_eps_m})")
        if int(self.dbscan_min_samples) < 1:
            problems.append(f"dbscan_min_samples must be >= 1 (got {self.dbscan_min_samples})")
        if not (self.far_cap_m > 0):
            problems.append(f"far_cap_m must be > 0 (got {self.far_cap_m})")
        if int(self.max_frustum_voxels) < 1:
            problems.append(f"max_frustum_voxels must be >= 1 (got {self.max_frustum_voxels})")
        if self.top_k is not None and int(self.top_k) < 1:
            problems.append(f"top_k must be >= 1 or None (got {self.top_k})")
        if problems:
            raise TagmapError("localization parameters: " + "; ".join(problems))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["levels"] = list(self.levels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LocalizationParams":
        """From ``to_dict`` output or a manifest's stage parameters (unknown keys and None values
        other than ``top_k`` are ignored, so defaults apply)."""
        known = {f for f in cls.__dataclass_fields__}
        return cls(
            **{
                k: (tuple(v) if k == "levels" else v)
                for k, v in d.items()
                if k in known and (v is not None or k == "top_k")
            }
        )


# --- voxel keys ------------------------------------------------------------------------------------
def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(n, 3) integer voxel indices -> int64 keys, monotone in lexicographic (i, j, k) order."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.size and (ijk.min() < -_BIAS or ijk.max() >= _BIAS):
        raise TagmapError(
            f"voxel index {int(np.abs(ijk).max())} exceeds the grid's range (+-{_BIAS}); the scene is too far "
            "from the world origin for this voxel size: raise --voxel-size or recentre the poses"
        )
    b = ijk + _BIAS
    return (b[:, 0] << (2 * _BITS)) | (b[:, 1] << _BITS) | b[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """int64 keys -> (n, 3) int64 voxel indices."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _BIAS


def voxel_centers(ijk: np.ndarray, voxel_size_m: float) -> np.ndarray:
    return (np.asarray(ijk, dtype=np.float64) + 0.5) * voxel_size_m


# --- frusta ------------------------------------------------------------------------------------------
def effective_planes(viewpoints: ViewpointTable, params: LocalizationParams) -> tuple[np.ndarray, np.ndarray]:
    """Per viewpoint (near, far) in metres as localization uses them."""
    near = viewpoints.near_m.astype(np.float64)
    near = np.where(np.isfinite(near) & (near >= 0), near, DEFAULT_NEAR_M)
    far = viewpoints.far_m.astype(np.float64)
    far = np.where(np.isfinite(far), np.minimum(far, params.far_cap_m), params.far_cap_m)
    return near, far


def frustum_voxel_estimate(fx, fy, width, height, near, far, voxel_size_m) -> np.ndarray:
    """Voxels a frustum needs: its volume (w h / (fx fy) (far^3 - near^3) / 3) over a voxel's."""
    far = np.maximum(far, near)
    volume = (np.asarray(width) * np.asarray(height)) / (np.asarray(fx) * np.asarray(fy)) * (far**3 - near**3) / 3.0
    return volume / voxel_size_m**3


def frustum_voxel_ijk(
    T_world_cam: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float,
    far: float,
    voxel_size_m: float,
) -> np.ndarray:
    """(n, 3) indices of the global-grid voxels whose centres lie in one frustum, sorted (i, j, k).

    A centre X is inside when, with ``X_cam = R^T (X - t)``: ``near <= z <= far``,
    ``0 <= fx x / z + cx <= width`` and ``0 <= fy y / z + cy <= height``. Only the cells of the
    frustum's bounding box are tested, a slab of cells at a time.
    """
    s = float(voxel_size_m)
    if not (far > near):
        return np.zeros((0, 3), dtype=np.int64)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    px = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=np.float64)
    rays = np.column_stack([(px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy, np.ones(4)])
    corners_cam = np.concatenate([rays * near, rays * far])
    corners = corners_cam @ R.T + t
    lo = np.ceil(corners.min(0) / s - 0.5).astype(np.int64)
    hi = np.floor(corners.max(0) / s - 0.5).astype(np.int64)
    if np.any(hi < lo):
        return np.zeros((0, 3), dtype=np.int64)
    Rt = R.T
    # camera coordinates of cell centres, separable per axis: X_cam = Rt[:, 0] cx_i + Rt[:, 1] cy_j + Rt[:, 2] cz_k - Rt t
    ci = (np.arange(lo[0], hi[0] + 1) + 0.5) * s
    cj = (np.arange(lo[1], hi[1] + 1) + 0.5) * s
    ck = (np.arange(lo[2], hi[2] + 1) + 0.5) * s
    offset = -Rt @ t
    nj, nk = len(cj), len(ck)
    slab = max(1, _CHUNK_CELLS // max(1, nj * nk))
    parts = []
    for a in range(0, len(ci), slab):
        ii = ci[a : a + slab]
        cam = [
            Rt[r, 0] * ii[:, None, None] + Rt[r, 1] * cj[None, :, None] + Rt[r, 2] * ck[None, None, :] + offset[r]
            for r in range(3)
        ]
        x, y, z = cam
        inside = (z >= near) & (z <= far)
        u = fx * x + cx * z
        inside &= (u >= 0) & (u <= width * z)
        v = fy * y + cy * z
        inside &= (v >= 0) & (v <= height * z)
        idx = np.nonzero(inside)
        if len(idx[0]):
            parts.append(np.column_stack([idx[0] + lo[0] + a, idx[1] + lo[1], idx[2] + lo[2]]))
    if not parts:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(parts).astype(np.int64)


@dataclass
class FrustumVoxels:
    """Frustum voxels of a set of viewpoints, computed once and shared by every tag.

    ``voxel_keys`` are the sorted unique keys of all frusta (the compact voxel ids index it);
    ``ids_of[row]`` are a viewpoint's compact voxel ids (sorted).
    """

    voxel_size_m: float
    voxel_keys: np.ndarray
    voxel_ijk: np.ndarray
    ids_of: dict[int, np.ndarray] = field(default_factory=dict)

    @classmethod
    def compute(
        cls, viewpoints: ViewpointTable, rows: Iterable[int], params: LocalizationParams, progress: bool = False
    ) -> "FrustumVoxels":
        rows = np.unique(np.asarray(list(rows), dtype=np.int64))
        near, far = effective_planes(viewpoints, params)
        s = params.voxel_size_m
        need = frustum_voxel_estimate(
            viewpoints.fx[rows],
            viewpoints.fy[rows],
            viewpoints.width[rows],
            viewpoints.height[rows],
            near[rows],
            far[rows],
            s,
        )
        too_big = np.flatnonzero(need > params.max_frustum_voxels)
        if len(too_big):
            r = rows[too_big[0]]
            raise TagmapError(
                f"viewpoint {viewpoints.viewpoint_id[r]!r} (and {len(too_big) - 1} more): its frustum to "
                f"{far[r]:.1f} m needs about {int(need[too_big[0]]):,} voxels of {s} m, more than "
                f"max_frustum_voxels={params.max_frustum_voxels:,}; lower the far cap (--far-cap), raise "
                "--voxel-size, or raise --max-frustum-voxels"
            )
        keys_per_row = []
        iterator: Iterable[int] = rows
        if progress:
            from tqdm import tqdm

            iterator = tqdm(rows, desc="frustum voxels", unit="view", file=sys.stderr)
        for r in iterator:
            ijk = frustum_voxel_ijk(
                viewpoints.T_world_cam[r],
                viewpoints.fx[r],
                viewpoints.fy[r],
                viewpoints.cx[r],
                viewpoints.cy[r],
                int(viewpoints.width[r]),
                int(viewpoints.height[r]),
                near[r],
                far[r],
                s,
            )
            keys_per_row.append(pack_keys(ijk))
        lengths = np.array([len(k) for k in keys_per_row], dtype=np.int64)
        all_keys = np.concatenate(keys_per_row) if keys_per_row else np.zeros(0, dtype=np.int64)
        voxel_keys, inverse = np.unique(all_keys, return_inverse=True)
        inverse = inverse.astype(np.int32 if len(voxel_keys) < 2**31 else np.int64)
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        ids_of = {int(r): inverse[bounds[i] : bounds[i + 1]] for i, r in enumerate(rows)}
        return cls(s, voxel_keys, unpack_keys(voxel_keys), ids_of)

    def nbytes(self) -> int:
        return self.voxel_keys.nbytes + self.voxel_ijk.nbytes + sum(a.nbytes for a in self.ids_of.values())


# --- DBSCAN on the voxel grid -------------------------------------------------------------------------
def neighbour_offsets(eps_cells: float) -> np.ndarray:
    """Integer offsets d with |d| <= eps_cells (the zero offset included), (m, 3) int64."""
    r = int(math.floor(eps_cells * (1 + _EPS_RTOL)))
    g = np.arange(-r, r + 1)
    d = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return d[(d**2).sum(1) <= eps_cells**2 * (1 + _EPS_RTOL)]


def _neighbour_table(ijk: np.ndarray, offsets: np.ndarray, dense_limit: int) -> np.ndarray:
    """(n, m) index of each point's neighbour at each offset, -1 where there is none.

    Small extents use a dense lookup grid (one gather); large ones binary search sorted keys.
    """
    n = len(ijk)
    r = int(np.abs(offsets).max()) if len(offsets) else 0
    lo = ijk.min(0) - r
    shape = ijk.max(0) + r - lo + 1
    if int(np.prod(shape)) <= dense_limit:
        strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
        grid = np.full(int(np.prod(shape)), -1, dtype=np.int32 if n < 2**31 else np.int64)
        lin = (ijk - lo) @ strides
        grid[lin] = np.arange(n)
        return grid[lin[:, None] + (offsets @ strides)[None, :]]
    keys = pack_keys(ijk)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    off_keys = (offsets[:, 0] << (2 * _BITS)) + (offsets[:, 1] << _BITS) + offsets[:, 2]
    q = keys[:, None] + off_keys[None, :]
    pos = np.minimum(np.searchsorted(sorted_keys, q), n - 1)
    return np.where(sorted_keys[pos] == q, order[pos], -1)


def grid_dbscan(ijk: np.ndarray, eps_cells: float, min_samples: int, dense_limit: int = _DENSE_CELLS) -> np.ndarray:
    """DBSCAN of points on an integer grid; the same labels as scikit-learn's DBSCAN.

    ``ijk`` are (n, 3) integer cells (unique); neighbours are cells within ``eps_cells`` (distance
    <= eps, the point itself included, as in scikit-learn). Core points have >= ``min_samples``
    neighbours; clusters are the connected components of core points. Like scikit-learn's
    expansion, clusters are numbered by their lowest-index core point and a border point joins
    the lowest-numbered cluster among its core neighbours. Noise is -1.

    When the points' bounding box (padded by eps) has at most ``dense_limit`` cells, the work is
    done on a dense occupancy grid (shifted sums count neighbours; ``scipy.ndimage.label`` joins
    core cells within the 3x3x3 cube, and the ball's offsets outside the cube merge those
    components); else through an explicit neighbour table.
    """
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    n = len(ijk)
    if n == 0:
        return np.full(0, -1, dtype=np.int64)
    offsets = neighbour_offsets(eps_cells)
    r = int(np.abs(offsets).max())
    lo = ijk.min(0) - r
    shape = ijk.max(0) + r - lo + 1
    if int(np.prod(shape)) <= dense_limit:
        return _dbscan_dense(ijk - lo, tuple(int(x) for x in shape), offsets, r, min_samples)
    return _dbscan_gather(ijk, eps_cells, min_samples, dense_limit)


def _number_clusters(labels_of_core: np.ndarray, core_idx: np.ndarray, n: int) -> np.ndarray:
    """Per point label: clusters renumbered 0.. by their lowest core point index; -1 elsewhere."""
    labels = np.full(n, -1, dtype=np.int64)
    uniq, first = np.unique(labels_of_core, return_index=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(core_idx[first], kind="stable")] = np.arange(len(uniq))
    labels[core_idx] = rank[np.searchsorted(uniq, labels_of_core)]
    return labels


def _forward(offsets: np.ndarray) -> np.ndarray:
    """The offsets that are lexicographically positive (one of each +-d pair)."""
    return offsets[
        (offsets[:, 0] > 0)
        | ((offsets[:, 0] == 0) & ((offsets[:, 1] > 0) | ((offsets[:, 1] == 0) & (offsets[:, 2] > 0))))
    ]


def _dbscan_dense(
    local: np.ndarray, shape: tuple[int, int, int], offsets: np.ndarray, r: int, min_samples: int
) -> np.ndarray:
    """grid_dbscan on a dense grid; ``local`` are cells at least ``r`` from the grid's faces."""
    return _dbscan_dense_layers(local, np.ones((1, len(local)), dtype=bool), shape, offsets, r, min_samples)[0]


def _ball_counts(occ: np.ndarray, offsets: np.ndarray, strides: np.ndarray, m: int) -> np.ndarray:
    """Per flat cell, the occupied cells at ``offsets`` (valid at cells at least r from the faces).

    The ball is split into runs along the last axis: for each (di, dj) a run of half-width
    h = max |dk|; run sums W_h are built once per h, then one shifted add per (di, dj) column
    (16 adds instead of 33 for eps = 2 cells).
    """
    total = len(occ)
    dtype = np.uint8 if len(offsets) < 255 else np.uint16
    columns: dict[tuple[int, int], int] = {}
    for di, dj, dk in offsets.tolist():
        columns[(di, dj)] = max(columns.get((di, dj), 0), abs(dk))
    runs: dict[int, np.ndarray] = {0: occ.astype(dtype)}
    for h in range(1, max(columns.values()) + 1):
        w = runs[h - 1].copy()
        w[h : total - h] += occ[2 * h :]  # + cell at +h
        w[h : total - h] += occ[: total - 2 * h]  # + cell at -h
        runs[h] = w
    count = np.zeros(total, dtype=dtype)
    target = count[m : total - m]
    for (di, dj), h in columns.items():
        o = int(di * strides[0] + dj * strides[1])
        target += runs[h][m + o : total - m + o]
    return count


def _dbscan_dense_layers(
    local: np.ndarray, member: np.ndarray, shape: tuple[int, int, int], offsets: np.ndarray, r: int, min_samples: int
) -> np.ndarray:
    """DBSCAN of several point subsets (layers) of the same cells at once, on one dense 4D grid.

    ``member[l, p]`` says whether cell ``local[p]`` belongs to layer ``l``. Returns (L, n) labels,
    each row what ``grid_dbscan(local[member[l]])`` gives (placed back at the member cells; -1 at
    non-members). Layers never connect: offsets act on the three spatial axes only.
    """
    n_layers, n = member.shape
    cells = shape[0] * shape[1] * shape[2]
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    lin = local @ strides
    layer_of, point_of = np.nonzero(member)  # sorted by layer, then point index
    flat = layer_of * cells + lin[point_of]
    total = n_layers * cells
    # Shifts act on the flat array: every member cell lies at least r cells from its layer's
    # faces, so at member cells a flat offset is exactly the spatial offset (what wraps around
    # rows or layers only lands on cells whose counts and labels are never read or are empty).
    flat_offsets = offsets @ strides
    m = int(np.abs(flat_offsets).max())
    occ = np.zeros(total, dtype=np.uint8)
    occ[flat] = 1
    count = _ball_counts(occ, offsets, strides, m)
    is_core = count[flat] >= min_samples
    labels = np.full((n_layers, n), -1, dtype=np.int64)
    if not is_core.any():
        return labels
    in_cube = np.all(np.abs(offsets) <= 1, axis=1)
    structure = np.zeros((3, 3, 3), dtype=bool)
    cube = offsets[in_cube] + 1
    structure[cube[:, 0], cube[:, 1], cube[:, 2]] = True
    # label core cells within the 3x3x3 structure, each layer on the bounding box of its core
    core_entries = np.flatnonzero(is_core)
    core_layer = layer_of[core_entries]
    core_local = local[point_of[core_entries]]
    lab = np.zeros(total, dtype=np.int32)
    n_lab = 0
    bounds = np.searchsorted(core_layer, np.arange(n_layers + 1))
    for layer in range(n_layers):
        a, b = bounds[layer], bounds[layer + 1]
        if a == b:
            continue
        cl = core_local[a:b]
        lo3 = cl.min(0)
        box = np.zeros(tuple(cl.max(0) - lo3 + 1), dtype=bool)
        box[cl[:, 0] - lo3[0], cl[:, 1] - lo3[1], cl[:, 2] - lo3[2]] = True
        sub, k = ndimage.label(box, structure=structure)
        lab[flat[core_entries[a:b]]] = sub[cl[:, 0] - lo3[0], cl[:, 1] - lo3[1], cl[:, 2] - lo3[2]] + n_lab
        n_lab += k
    comp = np.arange(n_lab + 1)
    # ball offsets beyond the cube (e.g. (2, 0, 0) for eps = 2 cells) merge cube components
    outer = _forward(offsets[~in_cube]) @ strides
    if len(outer):
        a_lab = lab[flat[core_entries]]
        b_lab = lab[flat[core_entries][:, None] + outer[None, :]]
        hit = (b_lab > 0) & (b_lab != a_lab[:, None])
        if hit.any():
            e = np.unique(np.stack([np.broadcast_to(a_lab[:, None], b_lab.shape)[hit], b_lab[hit]], axis=1), axis=0)
            graph = coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n_lab + 1, n_lab + 1))
            _, comp = connected_components(graph, directed=True, connection="weak")
    lab_flat = lab
    # clusters numbered by their lowest core point index within the layer; since entries are
    # sorted by (layer, point) and components never span layers, one global numbering does it
    comp_of_core = comp[lab_flat[flat[core_entries]]]
    entry_label = _number_clusters(comp_of_core, core_entries, len(flat))
    # border entries: the lowest cluster label among their core neighbours
    big = np.iinfo(np.int64).max
    non_core = np.flatnonzero(~is_core)
    if len(non_core):
        cluster_of_comp = np.full(int(comp.max()) + 1, big, dtype=np.int64)
        cluster_of_comp[comp_of_core] = entry_label[core_entries]
        cluster_of_lab = cluster_of_comp[comp]
        cluster_of_lab[0] = big
        nb = lab_flat[flat[non_core][:, None] + flat_offsets[None, :]]
        best = cluster_of_lab[nb].min(axis=1)
        ok = best != big
        entry_label[non_core[ok]] = best[ok]
    # per layer, number clusters from 0
    first_label = np.full(n_layers, 0, dtype=np.int64)
    has = entry_label >= 0
    if has.any():
        lay = layer_of[has]
        mins = np.full(n_layers, big, dtype=np.int64)
        np.minimum.at(mins, lay, entry_label[has])
        first_label = np.where(mins == big, 0, mins)
        entry_label[has] -= first_label[lay]
    labels[layer_of, point_of] = entry_label
    return labels


def multi_level_dbscan(
    ijk: np.ndarray, member: np.ndarray, eps_cells: float, min_samples: int, dense_limit: int = _DENSE_CELLS
) -> np.ndarray:
    """(L, n) labels: row l is ``grid_dbscan(ijk[member[l]])`` placed at the member points (-1 elsewhere).

    All layers (vote levels of one tag) are clustered in one dense 4D pass when it fits in
    ``dense_limit`` cells, else layer by layer.
    """
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    member = np.asarray(member, dtype=bool)
    n_layers, n = member.shape
    labels = np.full((n_layers, n), -1, dtype=np.int64)
    if n == 0:
        return labels
    offsets = neighbour_offsets(eps_cells)
    r = int(np.abs(offsets).max())
    lo = ijk.min(0) - r
    shape = ijk.max(0) + r - lo + 1
    if n_layers * int(np.prod(shape)) <= dense_limit:
        return _dbscan_dense_layers(ijk - lo, member, tuple(int(x) for x in shape), offsets, r, min_samples)
    for layer in range(n_layers):
        idx = np.flatnonzero(member[layer])
        labels[layer, idx] = grid_dbscan(ijk[idx], eps_cells, min_samples, dense_limit)
    return labels


def _dbscan_gather(ijk: np.ndarray, eps_cells: float, min_samples: int, dense_limit: int) -> np.ndarray:
    """grid_dbscan through an explicit (n, m) neighbour table and a sparse core-core graph."""
    n = len(ijk)
    labels = np.full(n, -1, dtype=np.int64)
    offsets = neighbour_offsets(eps_cells)
    nbr = _neighbour_table(ijk, offsets, dense_limit)
    core = np.count_nonzero(nbr >= 0, axis=1) >= min_samples
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    # core-core edges; half the offsets suffice for an undirected graph
    forward = np.flatnonzero(
        (offsets[:, 0] > 0)
        | ((offsets[:, 0] == 0) & ((offsets[:, 1] > 0) | ((offsets[:, 1] == 0) & (offsets[:, 2] > 0))))
    )
    core_rank = np.cumsum(core) - 1
    nf = nbr[core_idx][:, forward]
    valid = nf >= 0
    valid[valid] = core[nf[valid]]
    src = np.repeat(np.arange(len(core_idx)), np.count_nonzero(valid, axis=1))
    dst = core_rank[nf[valid]]
    m = len(core_idx)
    graph = coo_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(m, m)).tocsr()
    _, comp = connected_components(graph, directed=True, connection="weak")
    # number clusters by their lowest core index (core_idx is increasing)
    uniq_comp, first = np.unique(comp, return_index=True)
    rank = np.empty(len(uniq_comp), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(uniq_comp))
    labels[core_idx] = rank[comp]
    # border points: the lowest cluster label among their core neighbours
    non_core = np.flatnonzero(~core)
    if len(non_core):
        nb = nbr[non_core]
        ok = nb >= 0
        ok[ok] = core[nb[ok]]
        cand = np.where(ok, labels[np.where(ok, nb, 0)], np.iinfo(np.int64).max)
        best = cand.min(1)
        has_core = best != np.iinfo(np.int64).max
        labels[non_core[has_core]] = best[has_core]
    return labels


# --- per tag ----------------------------------------------------------------------------------------------
_COLUMNS = ("tag", "proposal_id", "votes", "level", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "n_voxels")


def _select_rows(tm: TagMap, tag: str, params: LocalizationParams) -> tuple[np.ndarray, np.ndarray]:
    """The kept viewpoint rows of a tag (top-K most confident when asked) and their weights."""
    obs = tm.observations(tag, kept_only=True)
    rows, conf = obs.rows.astype(np.int64), obs.confidence.astype(np.float64)
    if params.top_k is not None and len(rows) > params.top_k:
        # most confident first; unknown confidence last; ties by viewpoint row (deterministic)
        key = np.where(np.isnan(conf), np.inf, -conf)
        pick = np.lexsort((rows, key))[: int(params.top_k)]
        pick.sort()
        rows, conf = rows[pick], conf[pick]
    weights = np.where(np.isnan(conf), 1.0, conf)
    return rows, weights


def _level_threshold(level: float, max_votes: int) -> int:
    return max(1, int(math.ceil(level * max_votes - 1e-9)))


def _tag_proposals(
    tag: str, rows: np.ndarray, weights: np.ndarray, fv: FrustumVoxels, params: LocalizationParams
) -> dict[str, np.ndarray] | None:
    """Proposal columns of one tag (ranked, suppressed), or None when it has none."""
    if len(rows) == 0:
        return None
    parts = [fv.ids_of[int(r)] for r in rows]
    ids = np.concatenate(parts)
    if len(ids) == 0:
        return None
    n_grid = len(fv.voxel_keys)
    if len(ids) * _BINCOUNT_RATIO > n_grid:
        # many votes: counting over all the map's voxels beats sorting the votes
        full = np.bincount(ids, minlength=n_grid)
        uniq = np.flatnonzero(full)
        counts = full[uniq]
        if params.weight_by_confidence:
            w = np.bincount(ids, weights=np.repeat(weights, [len(p) for p in parts]), minlength=n_grid)[uniq]
    else:
        uniq, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
        if params.weight_by_confidence:
            w = np.bincount(inverse, weights=np.repeat(weights, [len(p) for p in parts]), minlength=len(uniq))
    max_votes = int(counts.max())
    if params.weight_by_confidence:
        w_max = float(w.max())
    s = params.voxel_size_m
    eps_cells = params.dbscan_eps_m / s
    found: dict[str, list] = {k: [] for k in ("level", "votes", "bmin", "bmax", "n_voxels", "score")}
    thresholds = [_level_threshold(level, max_votes) for level in params.levels]
    if params.weight_by_confidence:
        member = np.stack(
            [(w >= level * w_max * (1 - 1e-9)) & (w > 0) if level > 0 else (counts >= 1) for level in params.levels]
        )
        layer_of_level = np.arange(len(params.levels))
    else:
        # levels with the same vote threshold (few viewpoints) select the same voxels: cluster once
        distinct, layer_of_level = np.unique(np.asarray(thresholds), return_inverse=True)
        member = counts[None, :] >= distinct[:, None]
    ijk_all = fv.voxel_ijk[uniq]
    labels_all = multi_level_dbscan(ijk_all, member, eps_cells, int(params.dbscan_min_samples))
    for li, level in enumerate(params.levels):
        thr = thresholds[li]
        labels = labels_all[layer_of_level[li]]
        in_cluster = labels >= 0
        if not in_cluster.any():
            continue
        lab = labels[in_cluster]
        order = np.argsort(lab, kind="stable")
        lab = lab[order]
        centres = voxel_centers(ijk_all[in_cluster][order], s)
        change = np.empty(len(lab), dtype=bool)
        change[0] = True
        np.not_equal(lab[1:], lab[:-1], out=change[1:])
        starts = np.flatnonzero(change)
        bmin = np.minimum.reduceat(centres, starts, axis=0)
        bmax = np.maximum.reduceat(centres, starts, axis=0)
        flat = bmax - bmin <= 1e-12
        bmin = np.where(flat, bmin - s / 2, bmin)
        bmax = np.where(flat, bmax + s / 2, bmax)
        n_vox = np.diff(np.append(starts, len(lab)))
        found["level"].append(np.full(len(starts), level))
        found["votes"].append(np.full(len(starts), thr))
        found["bmin"].append(bmin)
        found["bmax"].append(bmax)
        found["n_voxels"].append(n_vox)
        if params.weight_by_confidence:
            found["score"].append(np.maximum.reduceat(w[in_cluster][order], starts))
    if not found["level"]:
        return None
    level = np.concatenate(found["level"])
    votes = np.concatenate(found["votes"])
    bmin = np.concatenate(found["bmin"])
    bmax = np.concatenate(found["bmax"])
    n_voxels = np.concatenate(found["n_voxels"])
    score = np.concatenate(found["score"]) if params.weight_by_confidence else None
    # containment suppression: p dies when it contains the box of any proposal of a higher level
    tol = 1e-9
    contains = np.all(bmin[:, None, :] <= bmin[None, :, :] + tol, axis=2) & np.all(
        bmax[:, None, :] >= bmax[None, :, :] - tol, axis=2
    )
    higher = level[None, :] > level[:, None]
    keep = ~np.any(contains & higher, axis=1)
    level, votes, bmin, bmax, n_voxels = level[keep], votes[keep], bmin[keep], bmax[keep], n_voxels[keep]
    if score is not None:
        score = score[keep]
    sort_keys = [bmin[:, 2], bmin[:, 1], bmin[:, 0], -n_voxels]
    if score is not None:
        sort_keys.append(-score)
    sort_keys.append(-votes)
    rank = np.lexsort(tuple(sort_keys))
    out = {
        "level": level[rank],
        "votes": votes[rank],
        "bmin": bmin[rank],
        "bmax": bmax[rank],
        "n_voxels": n_voxels[rank],
    }
    if score is not None:
        out["score"] = score[rank]
    return out


def _to_table(results: Sequence[tuple[str, dict]], weighted: bool) -> pa.Table:
    tags, pids = [], []
    cols: dict[str, list] = {k: [] for k in ("votes", "level", "bmin", "bmax", "n_voxels", "score")}
    for tag, r in results:
        n = len(r["level"])
        tags.extend([tag] * n)
        pids.extend(f"{tag}#{k}" for k in range(n))
        for k in ("votes", "level", "bmin", "bmax", "n_voxels"):
            cols[k].append(r[k])
        if weighted:
            cols["score"].append(r["score"])

    def cat(k: str, dtype, shape=(0,)):
        return np.concatenate(cols[k]).astype(dtype) if cols[k] else np.zeros(shape, dtype=dtype)

    bmin, bmax = cat("bmin", np.float64, (0, 3)), cat("bmax", np.float64, (0, 3))
    data = {
        "tag": pa.array(tags, pa.string()),
        "proposal_id": pa.array(pids, pa.string()),
        "votes": pa.array(cat("votes", np.int32)),
        "level": pa.array(cat("level", np.float32)),
        "xmin": pa.array(bmin[:, 0]),
        "ymin": pa.array(bmin[:, 1]),
        "zmin": pa.array(bmin[:, 2]),
        "xmax": pa.array(bmax[:, 0]),
        "ymax": pa.array(bmax[:, 1]),
        "zmax": pa.array(bmax[:, 2]),
        "n_voxels": pa.array(cat("n_voxels", np.int32)),
    }
    if weighted:
        data["score"] = pa.array(cat("score", np.float32))
    return artifacts.conform(pa.table(data), "proposals")


def empty_proposals(weighted: bool = False) -> pa.Table:
    return _to_table([], weighted)


# --- public API -------------------------------------------------------------------------------------------
def localize_all(
    tm: TagMap,
    params: LocalizationParams = LocalizationParams(),
    progress: bool = False,
    tags: Iterable[str] | None = None,
    frustum_voxels: FrustumVoxels | None = None,
) -> pa.Table:
    """Proposals of every tag of the map (or of ``tags``), rows sorted by tag then rank k.

    Each kept viewpoint's frustum voxels are computed once and shared by all tags.
    """
    tag_list = sorted(tm.unique_tags() if tags is None else set(tags))
    for t in tag_list:
        if t not in tm:
            raise TagmapError(f"tag {t!r} is not in the map")
    selected = {t: _select_rows(tm, t, params) for t in tag_list}
    if frustum_voxels is None:
        rows = np.concatenate([r for r, _ in selected.values()]) if selected else np.zeros(0, dtype=np.int64)
        frustum_voxels = FrustumVoxels.compute(tm.viewpoints, rows, params, progress=progress)
    iterator: Iterable[str] = tag_list
    if progress:
        from tqdm import tqdm

        iterator = tqdm(tag_list, desc="localize tags", unit="tag", file=sys.stderr)
    results = []
    for t in iterator:
        rows, weights = selected[t]
        r = _tag_proposals(t, rows, weights, frustum_voxels, params)
        if r is not None:
            results.append((t, r))
    return _to_table(results, params.weight_by_confidence)


def localize_tag(tm: TagMap, tag: str, params: LocalizationParams = LocalizationParams()) -> pa.Table:
    """Proposals of one tag (the same rows ``localize_all`` gives for it)."""
    if tag not in tm:
        raise TagmapError(f"tag {tag!r} is not in the map")
    return localize_all(tm, params, tags=[tag])
