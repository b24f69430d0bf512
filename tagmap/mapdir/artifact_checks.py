"""Value checks of loaded artifacts: what the column types cannot say (docs/verify.md).

A map whose values would give silently wrong answers or crash later (NaN or non-rigid poses, a
zero focal length, an image 2^30 pixels wide whose frustum size overflows, boxes with min > max,
malformed proposal ids, edges to missing nodes) is refused when it is loaded, with one
:class:`~tagmap.errors.SchemaError` line naming the file, the column, the row and the fix.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import SchemaError

MAX_IMAGE_SIDE = 100_000  # pixels; wider images are refused (frustum sizes would overflow)
MAX_COORDINATE_M = 1.0e7  # |x|, |y|, |z| and box sides in metres: beyond it is not a scene
RIGID_TOLERANCE = 1e-3  # |R R^T - I| and |det R - 1| of stored poses (float32 round trips pass)
_PROPOSAL_ID = re.compile(r"(?P<tag>.*)#(?P<k>\d+)\Z", re.S)  # any tag name: newlines too


def _where(path: Path | str | os.PathLike, column: str, row: int, ids: Any = None) -> str:
    vid = f" (viewpoint {ids[row]!r})" if ids is not None and row < len(ids) else ""
    return f"{path}: column {column!r} row {row}{vid}"


def _first(mask: np.ndarray) -> int | None:
    bad = np.flatnonzero(mask)
    return int(bad[0]) if len(bad) else None


def check_viewpoints(vt: Any, path: Path | str | os.PathLike) -> None:
    """Poses finite and rigid, intrinsics positive and finite, sizes 1..MAX_IMAGE_SIDE, planes sane."""
    ids = vt.viewpoint_id
    fix = "re-export the map (or fix the writer of this file)"
    for name in ("fx", "fy"):
        a = getattr(vt, name)
        r = _first(~(np.isfinite(a) & (a > 0)))
        if r is not None:
            raise SchemaError(f"{_where(path, name, r, ids)} is {a[r]!r}; focal lengths must be positive; {fix}")
    for name in ("cx", "cy"):
        a = getattr(vt, name)
        r = _first(~np.isfinite(a))
        if r is not None:
            raise SchemaError(f"{_where(path, name, r, ids)} is {a[r]!r}; principal points must be finite; {fix}")
    for name in ("width", "height"):
        a = getattr(vt, name).astype(np.int64)
        r = _first((a < 1) | (a > MAX_IMAGE_SIDE))
        if r is not None:
            raise SchemaError(
                f"{_where(path, name, r, ids)} is {int(a[r])}; image sizes must be 1 to {MAX_IMAGE_SIDE:,} pixels; "
                f"{fix}"
            )
    T = vt.T_world_cam
    if len(T):
        finite = np.isfinite(T).reshape(len(T), -1).all(axis=1)
        r = _first(~finite)
        if r is not None:
            raise SchemaError(f"{_where(path, 'T_world_cam', r, ids)} holds NaN or inf; poses must be finite; {fix}")
        R = T[:, :3, :3]
        ortho = np.abs(R @ np.transpose(R, (0, 2, 1)) - np.eye(3)).max(axis=(1, 2))
        det = np.abs(np.linalg.det(R) - 1.0)
        last = np.abs(T[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
        big = np.abs(T[:, :3, 3]).max(axis=1) > MAX_COORDINATE_M
        r = _first((ortho > RIGID_TOLERANCE) | (det > RIGID_TOLERANCE) | (last > RIGID_TOLERANCE) | big)
        if r is not None:
            what = "is beyond 1e7 m from the origin" if big[r] else "is not a rigid camera-to-world pose"
            raise SchemaError(f"{_where(path, 'T_world_cam', r, ids)} {what}; {fix}")
    near = vt.near_m.astype(np.float64)
    r = _first(np.isinf(near) | (near < 0))
    if r is not None:
        raise SchemaError(f"{_where(path, 'near_m', r, ids)} is {near[r]!r}; near planes must be >= 0 (or NaN); {fix}")
    for name in ("far_m", "depth_mean_m", "depth_median_m", "depth_p80_m"):
        a = getattr(vt, name).astype(np.float64)
        r = _first(a < 0)
        if r is not None:
            raise SchemaError(f"{_where(path, name, r, ids)} is {a[r]!r}; depths must be >= 0 (or NaN); {fix}")


def _float64(col: Any) -> np.ndarray:
    """A float Arrow column as float64 numpy, nulls as NaN, read from its buffers: pyarrow's
    ``to_numpy`` of a column with nulls imports pandas (0.15-0.2 s of every `tagmap localize`)."""
    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    dtype = {"float": np.float32, "double": np.float64}.get(str(arr.type))
    if dtype is None or len(arr) == 0:
        return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)
    size = np.dtype(dtype).itemsize
    values = np.frombuffer(arr.buffers()[1], dtype=dtype, count=len(arr), offset=arr.offset * size).astype(np.float64)
    if arr.null_count:
        bits = np.unpackbits(np.frombuffer(arr.buffers()[0], dtype=np.uint8), bitorder="little")
        values[bits[arr.offset : arr.offset + len(arr)] == 0] = np.nan
    return values


def _int64(col: Any) -> np.ndarray:
    """An integer Arrow column as int64 numpy, read from its buffer when it has no nulls (as
    ``_float64``: pyarrow's ``to_numpy`` imports pandas)."""
    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    dtype = {"int64": np.int64, "int32": np.int32, "int16": np.int16, "int8": np.int8}.get(str(arr.type))
    if dtype is None or arr.null_count or len(arr) == 0:
        return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.int64)
    size = np.dtype(dtype).itemsize
    return np.frombuffer(arr.buffers()[1], dtype=dtype, count=len(arr), offset=arr.offset * size).astype(np.int64)


def check_tags(tags: Any, path: Path | str | os.PathLike) -> None:
    """Confidences are NaN/null or within [0, 1]; every row has a tag (any non-empty string: a map
    written elsewhere is never refused for its names, which are escaped wherever they are shown;
    docs/artifacts.md, "Tag names")."""
    conf = _float64(tags.column("confidence"))
    r = _first(~np.isnan(conf) & ((conf < 0) | (conf > 1)))
    if r is not None:
        raise SchemaError(
            f"{path}: column 'confidence' row {r} is {conf[r]!r}; confidences are probabilities in [0, 1] "
            "(or null); re-export the map"
        )
    names = tags.column("tag").to_pylist()
    r = next((i for i, t in enumerate(names) if t is None or t == ""), None)
    if r is not None:
        raise SchemaError(f"{path}: column 'tag' row {r} is empty; every row needs a tag name; re-export the map")


def check_proposals(table: Any, path: Path | str | os.PathLike) -> None:
    """Boxes finite with min <= max, ids ``tag#k``, votes and voxel counts >= 0, levels in [0, 1]."""
    fix = "re-localize (tagmap localize MAP --all) or rebuild the map"
    cols = {c: _float64(table.column(c)) for c in _BOX}
    for c, a in cols.items():
        r = _first(~np.isfinite(a) | (np.abs(a) > MAX_COORDINATE_M))
        if r is not None:
            raise SchemaError(f"{path}: column {c!r} row {r} is {a[r]!r}; box corners must be finite metres; {fix}")
    for lo, hi in (("xmin", "xmax"), ("ymin", "ymax"), ("zmin", "zmax")):
        r = _first(cols[lo] > cols[hi])
        if r is not None:
            raise SchemaError(f"{path}: row {r} has {lo} > {hi}; {fix}")
    for c in ("votes", "n_voxels"):
        a = _int64(table.column(c))
        r = _first(a < 0)
        if r is not None:
            raise SchemaError(f"{path}: column {c!r} row {r} is {int(a[r])}; it must be >= 0; {fix}")
    level = _float64(table.column("level"))
    r = _first(~np.isfinite(level) | (level < 0) | (level > 1))
    if r is not None:
        raise SchemaError(f"{path}: column 'level' row {r} is {level[r]!r}; levels are in [0, 1]; {fix}")
    seen: set[str] = set()
    for i, (tag, pid) in enumerate(zip(table.column("tag").to_pylist(), table.column("proposal_id").to_pylist())):
        m = _PROPOSAL_ID.match(str(pid))
        if m is None or m.group("tag") != tag:
            raise SchemaError(f"{path}: column 'proposal_id' row {i} is {str(pid)[:80]!r}; ids are '<tag>#<k>'; {fix}")
        if pid in seen:
            raise SchemaError(f"{path}: proposal_id {str(pid)[:80]!r} appears twice (row {i}); {fix}")
        seen.add(pid)


_BOX = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")


def check_pose_graph(nodes: Any, edges: Any, path: Path | str) -> None:
    """Node positions finite, node ids unique, edge lengths finite and >= 0 (edges to missing nodes
    are refused by ``PoseGraph.from_tables``)."""
    fix = "rebuild the map"
    for c in ("x", "y", "z"):
        a = _float64(nodes.column(c))
        r = _first(~np.isfinite(a) | (np.abs(a) > MAX_COORDINATE_M))
        if r is not None:
            raise SchemaError(
                f"{path}: pose_graph_nodes column {c!r} row {r} is {a[r]!r}; positions must be finite; {fix}"
            )
    ids = _int64(nodes.column("node_id"))
    if len(np.unique(ids)) != len(ids):
        raise SchemaError(f"{path}: pose_graph_nodes node_id values are not unique; {fix}")
    length = _float64(edges.column("length_m"))
    r = _first(~np.isfinite(length) | (length < 0))
    if r is not None:
        raise SchemaError(
            f"{path}: pose_graph_edges column 'length_m' row {r} is {length[r]!r}; lengths are >= 0; {fix}"
        )
    known = set(ids.tolist())
    for c in ("src", "dst"):
        a = _int64(edges.column(c))
        r = next((i for i, v in enumerate(a.tolist()) if v not in known), None)
        if r is not None:
            raise SchemaError(
                f"{path}: pose_graph_edges column {c!r} row {r} names node {int(a[r])}, which pose_graph_nodes "
                f"lacks; {fix}"
            )
