"""Free-line tests against a map's ``mesh.ply`` in numpy: what the run-time tools use to set a
goal (``PoseGraph.entry``) without importing open3d (which pulls in dash and plotly and takes
longer to import than a whole ``tagmap ask`` may take).

- ``read_ply(path)``: vertices and triangles of a PLY file (binary little or big endian, or
  ASCII; triangle faces, as open3d writes them);
- ``TriangleGrid``: the triangles binned in a uniform grid of cells, so that a segment is tested
  only against the triangles of the cells it passes; ``segments_free`` has the semantics of
  ``tagmap.raycast.segments_free`` (hits within a tolerance of either end do not block), with a
  Moller-Trumbore test per candidate triangle;
- ``TriangleGrid.for_mesh_file(path, cache_dir)``: read (and check against the manifest) once,
  then keep the grid as ``mesh_grid-<sha256 prefix>.npz`` in the map's cache folder; a later
  process loads it when the mesh file has the same size, modification time and listed sha256.

The build (``build_pose_graph``, thousands of segments) keeps open3d's BVH ray casts; the two
agree on the project's meshes (a test compares them segment by segment).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from tagmap.errors import InputError

log = logging.getLogger("tagmap")

GRID_FORMAT = 1
MAX_CELLS_PER_AXIS = 256
MIN_CELL_M = 0.05
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _header(data: bytes, path: Path) -> tuple[str, list[tuple[str, int, list[tuple]]], int]:
    """(format, [(element, count, [(property, type) or ("list", count type, item type, name)])],
    offset of the body)."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header); rebuild the mesh")
    nl = data.find(b"\n", end)
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = "", []  # type: tuple[str, list[tuple[str, int, list[tuple]]]]
    for line in lines[1:]:
        f = line.split()
        if not f or f[0] in ("comment", "obj_info"):
            continue
        if f[0] == "format":
            fmt = f[1]
        elif f[0] == "element":
            elements.append((f[1], int(f[2]), []))
        elif f[0] == "property" and elements:
            if f[1] == "list":
                elements[-1][2].append(("list", f[2], f[3], f[4]))
            else:
                elements[-1][2].append((f[2], f[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: PLY format {fmt!r} is not supported; write it as binary or ASCII PLY")
    return fmt, elements, nl + 1


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, triangles (m, 3) int64) of a PLY mesh with triangle faces."""
    p = Path(path)
    data = p.read_bytes()
    fmt, elements, offset = _header(data, p)
    order = "<" if fmt == "binary_little_endian" else ">"
    vertices = np.zeros((0, 3))
    triangles = np.zeros((0, 3), np.int64)
    if fmt == "ascii":
        rows = data[offset:].decode("ascii", "replace").split("\n")
        at = 0
        for name, count, props in elements:
            part = rows[at : at + count]
            at += count
            if name == "vertex":
                cols = [i for i, pr in enumerate(props) if pr[0] in ("x", "y", "z")]
                vertices = np.array([[float(r.split()[i]) for i in cols] for r in part]).reshape(-1, 3)
            elif name == "face":
                listed = [[int(v) for v in r.split()] for r in part]
                if any(f[0] != 3 for f in listed):
                    raise InputError(f"{p}: faces that are not triangles; triangulate the mesh")
                triangles = np.array([f[1:4] for f in listed], np.int64).reshape(-1, 3)
        return vertices, triangles
    for name, count, props in elements:
        if any(pr[0] == "list" for pr in props):
            if name != "face" or len(props) != 1:
                raise InputError(f"{p}: element {name!r} with lists is not supported; write a plain triangle mesh")
            _l, ctype, itype, _n = props[0]
            dtype = np.dtype([("n", order + _PLY_TYPES[ctype]), ("i", order + _PLY_TYPES[itype], (3,))])
            need = offset + count * dtype.itemsize
            faces = np.frombuffer(data, dtype, count, offset) if need <= len(data) else None
            if faces is None or np.any(faces["n"] != 3):
                raise InputError(f"{p}: faces that are not triangles (or a truncated file); rebuild the mesh")
            triangles = faces["i"].astype(np.int64)
            offset = need
            continue
        dtype = np.dtype([(pr[0], order + _PLY_TYPES[pr[1]]) for pr in props])
        if offset + count * dtype.itemsize > len(data):
            raise InputError(f"{p}: truncated PLY file ({name} data missing); rebuild the mesh")
        values = np.frombuffer(data, dtype, count, offset)
        offset += count * dtype.itemsize
        if name == "vertex":
            vertices = np.column_stack([values[c].astype(np.float64) for c in ("x", "y", "z")])
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise InputError(f"{p}: a face names a vertex the file does not have; rebuild the mesh")
    return vertices, triangles


class TriangleGrid:
    """Triangles binned by the grid cells their bounding boxes touch."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, cell_m: float | None = None) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        self.triangles = np.ascontiguousarray(triangles, dtype=np.int32).reshape(-1, 3)
        m = len(self.triangles)
        if m == 0:
            self.origin, self.cell, self.dims = np.zeros(3), 1.0, np.ones(3, np.int64)
            self.keys = self.offsets = self.ids = np.zeros(0, np.int64)
            self.offsets = np.zeros(1, np.int64)
            return
        tri = self.vertices[self.triangles].astype(np.float64)  # (m, 3, 3)
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        self.origin = lo.min(axis=0) - 1e-6
        extent = hi.max(axis=0) - self.origin + 1e-6
        self.cell = float(cell_m) if cell_m else max(MIN_CELL_M, float(extent.max()) / MAX_CELLS_PER_AXIS)
        self.dims = np.maximum(1, np.ceil(extent / self.cell).astype(np.int64))
        c0 = self._cells(lo)
        c1 = self._cells(hi)
        span = c1 - c0 + 1
        n = span.prod(axis=1)
        tid = np.repeat(np.arange(m), n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)  # index within each triangle's box
        sx, sy = np.repeat(span[:, 0], n), np.repeat(span[:, 1], n)
        cx = np.repeat(c0[:, 0], n) + k % sx
        cy = np.repeat(c0[:, 1], n) + (k // sx) % sy
        cz = np.repeat(c0[:, 2], n) + k // (sx * sy)
        key = self._key(np.column_stack([cx, cy, cz]))
        order = np.argsort(key, kind="stable")
        key, self.ids = key[order], tid[order].astype(np.int32)
        self.keys, starts = np.unique(key, return_index=True)
        self.offsets = np.r_[starts, len(key)].astype(np.int64)

    def _cells(self, p: np.ndarray) -> np.ndarray:
        return np.clip(np.floor((p - self.origin) / self.cell).astype(np.int64), 0, self.dims - 1)

    def _key(self, c: np.ndarray) -> np.ndarray:
        return c[:, 0] + self.dims[0] * (c[:, 1] + self.dims[1] * c[:, 2])

    def _candidates(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Triangles in the cells a segment's short pieces touch (a superset of those it can hit)."""
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / (0.5 * self.cell))))
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        pts = a + t * (b - a)
        lo = self._cells(np.minimum(pts[:-1], pts[1:]) - 1e-9)
        hi = self._cells(np.maximum(pts[:-1], pts[1:]) + 1e-9)
        corners = np.concatenate(
            [
                np.column_stack([(lo, hi)[i][:, 0], (lo, hi)[j][:, 1], (lo, hi)[k][:, 2]])
                for i in (0, 1)
                for j in (0, 1)
                for k in (0, 1)
            ]
        )
        keys = np.unique(self._key(corners))
        pos = np.searchsorted(self.keys, keys)
        ok = pos < len(self.keys)
        ok[ok] &= self.keys[pos[ok]] == keys[ok]
        pos = pos[ok]
        if not len(pos):
            return np.zeros(0, np.int64)
        parts = [self.ids[self.offsets[q] : self.offsets[q + 1]] for q in pos]
        return np.unique(np.concatenate(parts))

    def segments_free(
        self,
        starts: np.ndarray,
        ends: np.ndarray,
        start_tolerance_m: float = 0.0,
        end_tolerance_m: float = 0.0,
    ) -> np.ndarray:
        """(k,) bool: True where ``starts[i] -> ends[i]`` crosses no triangle; hits within
        ``start_tolerance_m`` of the start or ``end_tolerance_m`` of the end do not block, and
        segments no longer than the two tolerances together are free (as
        ``tagmap.raycast.segments_free``)."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
        free = np.ones(len(starts), dtype=bool)
        if not len(self.keys):
            return free
        for i in range(len(starts)):
            d = ends[i] - starts[i]
            length = float(np.linalg.norm(d))
            if length <= start_tolerance_m + end_tolerance_m:
                continue
            u = d / length
            a = starts[i] + u * start_tolerance_m
            span = length - start_tolerance_m - end_tolerance_m
            cand = self._candidates(a, a + u * span)
            if len(cand):
                free[i] = not _hits(self.vertices[self.triangles[cand]].astype(np.float64), a, u, span)
        return free

    # --- the cache ------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "vertices": self.vertices,
            "triangles": self.triangles,
            "origin": self.origin,
            "cell": np.array([self.cell]),
            "dims": self.dims,
            "keys": self.keys,
            "offsets": self.offsets,
            "ids": self.ids,
        }

    @classmethod
    def from_arrays(cls, a) -> TriangleGrid:
        g = cls.__new__(cls)
        g.vertices, g.triangles = a["vertices"], a["triangles"]
        g.origin, g.cell, g.dims = a["origin"], float(a["cell"][0]), a["dims"]
        g.keys, g.offsets, g.ids = a["keys"], a["offsets"], a["ids"]
        return g

    @classmethod
    def for_mesh_file(cls, path: str | os.PathLike, cache_dir: Path | None = None) -> TriangleGrid:
        """The grid of a mesh file: from the cache folder when it holds one for this very file
        (same size, modification time and manifest sha256), else read (checked against the
        manifest beside it), binned and written there."""
        from tagmap.mapdir import integrity

        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: mesh not found")
        st = p.stat()
        listed = (integrity.listed_files(integrity.read_manifest(p.parent / integrity.MANIFEST_FILE)) or {}).get(
            p.name, {}
        )
        stamp = {"format": GRID_FORMAT, "bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": listed.get("sha256")}
        digest = str(listed.get("sha256") or f"{st.st_size}-{st.st_mtime_ns}")[:16]
        cache = cache_dir / f"mesh_grid-{digest}.npz" if cache_dir is not None else None
        if cache is not None and cache.is_file():
            try:
                with np.load(cache, allow_pickle=False) as a:
                    if json.loads(str(a["stamp"])) == stamp:
                        return cls.from_arrays(a)
            except (OSError, ValueError, KeyError):
                pass
        integrity.check_file_on_disk(p)  # a published mesh.ply: as the manifest lists it
        grid = cls(*read_ply(p))
        if cache is not None:
            from tagmap.mapdir.atomic import atomic_path

            try:
                cache.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(cache, suffix=".npz") as tmp:
                    arrays: dict = {"stamp": np.array(json.dumps(stamp)), **grid.to_arrays()}
                    np.savez(tmp, **arrays)
            except OSError as exc:  # a cache is an optimisation: say so and go on
                log.warning("%s: could not write the mesh grid cache (%s)", cache, exc)
        return grid


def _hits(tri: np.ndarray, origin: np.ndarray, u: np.ndarray, span: float) -> bool:
    """Does the ray ``origin + t u`` hit one of the triangles ``tri`` (k, 3, 3) with 0 <= t < span
    (Moller-Trumbore, both faces)?"""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pv = np.cross(u, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = origin - v0
    bu = np.einsum("ij,ij->i", tv, pv) * inv
    qv = np.cross(tv, e1)
    bv = (qv @ u) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    eps = 1e-9
    hit = ok & (bu >= -eps) & (bv >= -eps) & (bu + bv <= 1 + eps) & (t >= 0) & (t < span)
    return bool(hit.any())
