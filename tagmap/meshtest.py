"""Free-line tests against a map's ``mesh.ply`` in numpy: what the run-time tools use to set a
goal (``PoseGraph.entry``) without importing open3d (which pulls in dash and plotly and takes
longer to import than a whole ``tagmap ask`` may take).

- ``read_ply(path)``: vertices and triangles of a PLY file (binary little or big endian, or
  ASCII; triangle faces, as open3d writes them);
- ``TriangleSet``: the triangles and their axis-aligned boxes (computed on the first test, about
  0.1 s for a million triangles); ``segments_free`` tests a segment only against the triangles
  whose boxes meet the boxes of its short pieces, with a Moller-Trumbore test per candidate, and
  has the semantics of ``tagmap.raycast.segments_free`` (hits within a tolerance of either end do
  not block);
- ``TriangleSet.for_mesh_file(path, cache_dir)``: read the file and check it against the manifest
  (its sha256); the check is recorded as ``mesh_checked-<sha256 prefix>.json`` in the map's cache
  folder, so a later process trusts the file while it keeps its size and modification time.

Nothing is binned or written per mesh: a fresh process reads the PLY (tens of ms for a 40 MB
mesh) and needs no cache to be fast. The build (``build_pose_graph``, thousands of segments) keeps
open3d's BVH ray casts; the two agree on the project's meshes (a test compares them segment by
segment).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.raycast import trimmed_segments

log = logging.getLogger("tagmap")

CHECK_FORMAT = 1
PIECE_M = 0.5  # a segment's boxes are those of pieces this long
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
    v, t = parse_ply(p.read_bytes(), p)
    return v.astype(np.float64), t.astype(np.int64)


def parse_ply(data: bytes, p: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float32, triangles (m, 3) intp) of the bytes of a PLY mesh file ``p``."""
    fmt, elements, offset = _header(data, p)
    order = "<" if fmt == "binary_little_endian" else ">"
    vertices = np.zeros((0, 3), np.float32)
    triangles = np.zeros((0, 3), np.intp)
    if fmt == "ascii":
        rows = data[offset:].decode("ascii", "replace").split("\n")
        at = 0
        for name, count, props in elements:
            part = rows[at : at + count]
            at += count
            if name == "vertex":
                cols = [i for i, pr in enumerate(props) if pr[0] in ("x", "y", "z")]
                vertices = np.array([[float(r.split()[i]) for i in cols] for r in part], np.float32).reshape(-1, 3)
            elif name == "face":
                listed = [[int(v) for v in r.split()] for r in part]
                if any(f[0] != 3 for f in listed):
                    raise InputError(f"{p}: faces that are not triangles; triangulate the mesh")
                triangles = np.array([f[1:4] for f in listed], np.intp).reshape(-1, 3)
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
            triangles = faces["i"].astype(np.intp)
            offset = need
            continue
        dtype = np.dtype([(pr[0], order + _PLY_TYPES[pr[1]]) for pr in props])
        if offset + count * dtype.itemsize > len(data):
            raise InputError(f"{p}: truncated PLY file ({name} data missing); rebuild the mesh")
        values = np.frombuffer(data, dtype, count, offset)
        offset += count * dtype.itemsize
        if name == "vertex":
            vertices = np.empty((count, 3), np.float32)
            for k, c in enumerate(("x", "y", "z")):
                vertices[:, k] = values[c]
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise InputError(f"{p}: a face names a vertex the file does not have; rebuild the mesh")
    return vertices, triangles


class TriangleSet:
    """A mesh's triangles and their axis-aligned boxes (computed on the first test)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, cell_m: float | None = None) -> None:
        """``cell_m``: the length of the pieces a segment's candidate triangles are gathered by
        (default ``PIECE_M``)."""
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        self.triangles = np.ascontiguousarray(triangles, dtype=np.intp).reshape(-1, 3)
        self.piece_m = float(cell_m) if cell_m else PIECE_M
        self._boxes: tuple[np.ndarray, np.ndarray] | None = None

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): (3, m) float32, each triangle's box per axis."""
        if self._boxes is None:
            m = len(self.triangles)
            lo, hi = np.empty((3, m), np.float32), np.empty((3, m), np.float32)
            corners = [np.ascontiguousarray(self.triangles[:, j]) for j in range(3)]
            for k in range(3):
                c = np.ascontiguousarray(self.vertices[:, k])
                a, b, d = c[corners[0]], c[corners[1]], c[corners[2]]
                np.minimum(np.minimum(a, b, out=lo[k]), d, out=lo[k])
                np.maximum(np.maximum(a, b, out=hi[k]), d, out=hi[k])
            self._boxes = (lo, hi)
        return self._boxes

    @staticmethod
    def _meets(lo: np.ndarray, hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
        """Which of the boxes (lo, hi: (3, k)) meet the box [box_lo, box_hi]."""
        ok = (hi[0] >= box_lo[0]) & (lo[0] <= box_hi[0])
        for k in (1, 2):
            ok &= (hi[k] >= box_lo[k]) & (lo[k] <= box_hi[k])
        return ok

    def _candidates(self, a: np.ndarray, b: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Of the triangles ``rows``, those whose boxes meet the box of a piece of a -> b."""
        lo, hi = self.boxes()
        lo, hi = lo[:, rows], hi[:, rows]
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / self.piece_m)))
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        pts = a + t * (b - a)
        hit = np.zeros(len(rows), bool)
        for p, q in zip(pts[:-1], pts[1:]):
            hit |= self._meets(lo, hi, np.minimum(p, q) - 1e-6, np.maximum(p, q) + 1e-6)
        return rows[hit]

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
        n, todo, u, a, span = trimmed_segments(starts, ends, start_tolerance_m, end_tolerance_m)
        free = np.ones(n, dtype=bool)
        if not len(self.triangles) or not len(todo):
            return free
        b = a + u * span[:, None]
        lo, hi = self.boxes()
        near = np.flatnonzero(self._meets(lo, hi, np.minimum(a, b).min(0) - 1e-6, np.maximum(a, b).max(0) + 1e-6))
        if not len(near):
            return free
        for j, i in enumerate(todo):
            cand = self._candidates(a[j], b[j], near)
            if len(cand):
                tri = self.vertices[self.triangles[cand]].astype(np.float64)
                free[i] = not _hits(tri, a[j], u[j], float(span[j]))
        return free

    @classmethod
    def for_mesh_file(cls, path: str | os.PathLike, cache_dir: Path | None = None) -> TriangleSet:
        """The triangles of a published mesh file, checked against the manifest beside it (its
        sha256) unless ``cache_dir`` records that this very file (same size and modification
        time, same listed sha256) was checked before."""
        from tagmap.files import read_regular
        from tagmap.mapdir import integrity

        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: mesh not found")
        data = read_regular(p, "rebuild the map")
        st = p.stat()
        manifest = integrity.read_manifest(p.parent / integrity.MANIFEST_FILE)
        listed = (integrity.listed_files(manifest) or {}).get(p.name, {})
        stamp = {
            "format": CHECK_FORMAT,
            "bytes": st.st_size,
            "mtime_ns": st.st_mtime_ns,
            "sha256": listed.get("sha256"),
        }
        digest = str(listed.get("sha256") or f"{st.st_size}-{st.st_mtime_ns}")[:16]
        record = cache_dir / f"mesh_checked-{digest}.json" if cache_dir is not None else None
        checked = False
        if record is not None and record.is_file():
            try:
                checked = json.loads(record.read_text()) == stamp
            except (OSError, ValueError):
                checked = False
        if not checked:
            integrity.check_file(p, data, integrity.manifest_run_hash(manifest))  # as the manifest lists it
            if record is not None and listed.get("sha256"):
                from tagmap.mapdir.atomic import atomic_path

                try:
                    record.parent.mkdir(parents=True, exist_ok=True)
                    with atomic_path(record, suffix=".json") as tmp:
                        Path(tmp).write_text(json.dumps(stamp))
                except OSError as exc:  # a record is an optimisation: say so and go on
                    log.warning("%s: could not record the mesh check (%s)", record, exc)
        return cls(*parse_ply(data, p))


TriangleGrid = TriangleSet  # the name of the set when it binned its triangles in a grid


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
