"""The pose graph: where a camera has been is free space, so paths between camera centres are
walkable. Distances between places (points or boxes) run over this graph (paper, section 3.3).

Nodes are the kept viewpoints' camera centres; an edge joins two nodes within ``radius_m`` whose
straight segment does not cross the scene mesh (when one is given), weighted by its length.
A distance query enters and leaves the graph at the nearest node that the place (the query point,
or the point of a box nearest to the node) sees along a free line:
total = leg + shortest path + leg. Unreachable places (disconnected components, or no node in a
free line) give ``inf``.

Collision tests: a mesh given as an open3d object (the build) is tested with batched ray casts
against an open3d ``RaycastingScene``; a mesh file (a published map's ``mesh.ply``, read on the
first test) with numpy (``tagmap.meshtest``), so the run-time tools never import open3d. Paths
are A* searches in plain Python (``heapq``, guided by the straight-line distance, so as short as
Dijkstra's): loading a map imports no scipy either.
"""

from __future__ import annotations

import heapq
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tagmap.errors import InputError
from tagmap.mapdir import artifacts
from tagmap.viewpoints import ViewpointTable

# Hits closer than this to either end of a segment do not block it (a box face or a camera may
# sit on a surface).
DEFAULT_FREE_LINE_TOLERANCE_M = 0.05


def as_tensor_mesh(mesh: Any):
    """An open3d tensor TriangleMesh from a tensor or legacy mesh (or a path); None if empty."""
    if mesh is None:
        return None
    import open3d as o3d

    if isinstance(mesh, (str, os.PathLike)):
        from tagmap.mapdir import integrity

        path = Path(mesh)
        if path.is_file():
            integrity.check_file_on_disk(path)  # a published mesh.ply: as the manifest lists it
        if not path.exists():
            raise InputError(f"{path}: mesh not found")
        mesh = o3d.t.io.read_triangle_mesh(str(path))
    if isinstance(mesh, o3d.geometry.TriangleMesh):
        mesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    if not isinstance(mesh, o3d.t.geometry.TriangleMesh):
        raise TypeError(f"expected an open3d TriangleMesh, got {type(mesh).__name__}")
    if "indices" not in mesh.triangle or mesh.triangle.indices.shape[0] == 0:
        return None
    # RaycastingScene wants float32 vertices and uint32 indices
    vertices = mesh.vertex.positions.numpy().astype(np.float32)
    triangles = mesh.triangle.indices.numpy().astype(np.uint32)
    out = o3d.t.geometry.TriangleMesh()
    out.vertex.positions = o3d.core.Tensor(vertices)
    out.triangle.indices = o3d.core.Tensor(triangles)
    return out


class SegmentTester:
    """Batched free-line tests of straight segments against a triangle mesh.

    A mesh given as a path is read on the first test, in numpy (``tagmap.meshtest.TriangleSet``;
    its manifest check is recorded in ``cache_dir()`` when given: ``TagMapTools.open`` pays neither
    for open3d nor for the mesh until a distance or a goal needs them); mesh objects are converted now and tested with
    open3d ray casts.
    """

    def __init__(
        self,
        mesh: Any = None,
        tolerance_m: float = DEFAULT_FREE_LINE_TOLERANCE_M,
        cache_dir: Callable[[], Path] | None = None,
    ) -> None:
        self.tolerance_m = float(tolerance_m)
        self._source = mesh
        self._cache_dir = cache_dir
        self._loaded = False
        self._mesh = None
        self._scene = None
        self._grid: Any = None
        if mesh is not None and not isinstance(mesh, (str, os.PathLike)):
            self._load()

    def _load(self) -> None:
        if self._loaded:
            return
        if isinstance(self._source, (str, os.PathLike)):
            from tagmap.meshtest import TriangleSet

            cache = self._cache_dir() if self._cache_dir is not None else None
            grid = TriangleSet.for_mesh_file(self._source, cache)
            self._grid = grid if len(grid.triangles) else None
        else:
            self._mesh = as_tensor_mesh(self._source)
            if self._mesh is not None:
                from tagmap.raycast import raycasting_scene

                self._scene = raycasting_scene(self._mesh.vertex.positions.numpy(), self._mesh.triangle.indices.numpy())
        self._loaded = True

    @property
    def mesh(self):
        """The open3d tensor mesh of a mesh given as an object (None for a file or no mesh)."""
        self._load()
        return self._mesh

    @property
    def has_mesh(self) -> bool:
        self._load()
        return self._scene is not None or self._grid is not None

    def free(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(k,) bool: True where the segment start->end crosses no triangle (hits within the
        tolerance of either end do not count)."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
        long = np.linalg.norm(ends - starts, axis=1) > 2 * self.tolerance_m
        if not long.any():  # nothing to test: no need to read the mesh
            return np.ones(len(starts), dtype=bool)
        self._load()
        if self._grid is not None:
            return self._grid.segments_free(starts, ends, self.tolerance_m, self.tolerance_m)
        if self._scene is None:
            return np.ones(len(starts), dtype=bool)
        from tagmap.raycast import segments_free

        return segments_free(self._scene, starts, ends, self.tolerance_m, self.tolerance_m)


@dataclass
class GraphPath:
    """One distance query's answer (JSON-friendly through ``to_dict``)."""

    length_m: float
    reachable: bool
    entry_node: int | None = None
    exit_node: int | None = None
    entry_leg_m: float = math.nan
    exit_leg_m: float = math.nan
    graph_m: float = math.nan
    nodes: list[int] = field(default_factory=list)
    reason: str | None = None

    def to_dict(self) -> dict:
        def num(x: float) -> float | None:
            return None if (x is None or not math.isfinite(x)) else float(x)

        return {
            "length_m": num(self.length_m),
            "reachable": self.reachable,
            "entry_node": self.entry_node,
            "exit_node": self.exit_node,
            "entry_leg_m": num(self.entry_leg_m),
            "exit_leg_m": num(self.exit_leg_m),
            "graph_m": num(self.graph_m),
            "n_path_nodes": len(self.nodes),
            "reason": self.reason,
        }


def route(graph: PoseGraph | None, start: np.ndarray, goal: np.ndarray) -> tuple[dict | None, str | None]:
    """The path from ``start`` to ``goal`` as the tools report it (``length_m``, ``points``,
    ``method``, ``start``; coordinates rounded to the micrometre), or ``(None, reason)`` when the
    graph has no path: over the pose graph when there is one with nodes, else a straight line."""

    def pt(p: np.ndarray) -> list[float]:
        return [round(float(v), 6) for v in p]

    if graph is not None and graph.n_nodes:
        gp = graph.path(start, goal)
        if not gp.reachable:
            return None, f"no path from the start to the goal: {gp.reason}"
        mids = graph.node_positions(gp.nodes) if gp.nodes else np.zeros((0, 3))
        pts = np.vstack([start[None], mids, goal[None]])
        keep = np.r_[True, np.any(np.abs(np.diff(pts, axis=0)) > 1e-9, axis=1)]
        path = {"length_m": round(float(gp.length_m), 6), "points": [pt(p) for p in pts[keep]], "method": "pose_graph"}
    else:
        path = {
            "length_m": round(float(np.linalg.norm(goal - start)), 6),
            "points": [pt(start), pt(goal)],
            "method": "straight_line",
        }
    path["start"] = pt(start)
    return path, None


def _place(p: Any) -> tuple[np.ndarray, np.ndarray]:
    """A point (3 numbers) or a box (6 numbers: xmin, ymin, zmin, xmax, ymax, zmax) -> (lo, hi)."""
    a = np.asarray(p, dtype=np.float64).reshape(-1)
    if a.shape == (3,):
        return a, a
    if a.shape == (6,):
        lo, hi = a[:3], a[3:]
        if np.any(hi < lo):
            raise ValueError(f"box {a.tolist()} has max < min")
        return lo, hi
    raise ValueError(f"a place is 3 numbers (point) or 6 (box), got {a.size}")


class PoseGraph:
    """Camera centres joined by collision-free edges; shortest paths between places."""

    def __init__(
        self,
        positions: np.ndarray,
        src: np.ndarray,
        dst: np.ndarray,
        length_m: np.ndarray,
        node_ids: np.ndarray | None = None,
        viewpoint_ids: Sequence[str | None] | None = None,
        mesh: Any = None,
        free_line_tolerance_m: float = DEFAULT_FREE_LINE_TOLERANCE_M,
        mesh_cache_dir: Callable[[], Path] | None = None,
    ) -> None:
        """``src``/``dst`` are row indices into ``positions`` (not node ids); ``mesh_cache_dir``:
        where the grid of a mesh file is kept (``SegmentTester``)."""
        self.positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        n = len(self.positions)
        self.node_ids = np.arange(n, dtype=np.int64) if node_ids is None else np.asarray(node_ids, dtype=np.int64)
        self.viewpoint_ids = list(viewpoint_ids) if viewpoint_ids is not None else [None] * n
        self.src = np.asarray(src, dtype=np.int64)
        self.dst = np.asarray(dst, dtype=np.int64)
        self.length_m = np.asarray(length_m, dtype=np.float64)
        self.tester = SegmentTester(mesh, free_line_tolerance_m, mesh_cache_dir)
        self.run_hash: str | None = None  # the build that published the graph it was loaded from
        # adjacency in CSR form, both directions (zero-length edges keep a tiny weight)
        heads = np.r_[self.src, self.dst]
        order = np.argsort(heads, kind="stable")
        self._indptr = np.searchsorted(heads[order], np.arange(n + 1)).astype(np.int64)
        self._indices = np.r_[self.dst, self.src][order]
        self._weights = np.maximum(np.r_[self.length_m, self.length_m], 1e-12)[order]
        self._adjacency: dict[int, list[tuple[float, int]]] | None = None
        self._h_scale = 0.0
        self._component: np.ndarray | None = None

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def from_tables(cls, nodes: pa.Table, edges: pa.Table, mesh: Any = None, **kw) -> PoseGraph:
        nodes = artifacts.conform(nodes, "pose_graph_nodes")
        edges = artifacts.conform(edges, "pose_graph_edges")
        node_ids = artifacts._to_numpy(nodes.column("node_id")).astype(np.int64)
        if len(np.unique(node_ids)) != len(node_ids):
            raise InputError("pose_graph_nodes.parquet: node_id values are not unique; rebuild the pose graph")
        positions = (
            np.column_stack([artifacts._to_numpy(nodes.column(c)) for c in ("x", "y", "z")])
            if len(node_ids)
            else np.zeros((0, 3))
        )
        order = np.argsort(node_ids)
        src_id = artifacts._to_numpy(edges.column("src")).astype(np.int64)
        dst_id = artifacts._to_numpy(edges.column("dst")).astype(np.int64)
        pos_s = np.searchsorted(node_ids[order], src_id)
        pos_d = np.searchsorted(node_ids[order], dst_id)
        ok = (pos_s < len(order)) & (pos_d < len(order))
        ok[ok] &= (node_ids[order][pos_s[ok]] == src_id[ok]) & (node_ids[order][pos_d[ok]] == dst_id[ok])
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise InputError(
                f"pose_graph_edges.parquet: edge {bad} ({src_id[bad]} -> {dst_id[bad]}) names a node that "
                "pose_graph_nodes.parquet lacks; rebuild the pose graph"
            )
        return cls(
            positions,
            order[pos_s],
            order[pos_d],
            artifacts._to_numpy(edges.column("length_m")).astype(np.float64),
            node_ids,
            nodes.column("viewpoint_id").to_pylist(),
            mesh=mesh,
            **kw,
        )

    @classmethod
    def load(cls, map_dir: str | os.PathLike, **kw) -> PoseGraph | None:
        """The map directory's pose graph (None when it has none), with ``mesh.ply`` if present
        (read on the first free-line test; ``mesh_cache_dir=`` says where its grid is kept)."""
        d = Path(map_dir)
        tables = artifacts.read_pose_graph(d)
        if tables is None:
            return None
        from tagmap.mapdir import integrity

        mesh_path = d / artifacts.MESH_FILE
        mesh = mesh_path if mesh_path.exists() else None
        graph = cls.from_tables(*tables, mesh=mesh, **kw)
        graph.run_hash = integrity.check_one_run(d, integrity.stamped(("nodes", "edges"), tables))
        return graph

    def to_tables(self) -> tuple[pa.Table, pa.Table]:
        nodes = pa.table(
            {
                "node_id": pa.array(self.node_ids.astype(np.int32)),
                "viewpoint_id": pa.array(self.viewpoint_ids, pa.string()),
                "x": pa.array(self.positions[:, 0]),
                "y": pa.array(self.positions[:, 1]),
                "z": pa.array(self.positions[:, 2]),
            }
        )
        edges = pa.table(
            {
                "src": pa.array(self.node_ids[self.src].astype(np.int32)),
                "dst": pa.array(self.node_ids[self.dst].astype(np.int32)),
                "length_m": pa.array(self.length_m),
            }
        )
        return artifacts.conform(nodes, "pose_graph_nodes"), artifacts.conform(edges, "pose_graph_edges")

    # --- queries ---------------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return len(self.positions)

    @property
    def n_edges(self) -> int:
        return len(self.src)

    @property
    def has_mesh(self) -> bool:
        return self.tester.has_mesh

    @property
    def component(self) -> np.ndarray:
        """The connected component of each node (labels 0, 1, ... in order of first node)."""
        if self._component is None:
            comp = np.full(self.n_nodes, -1, dtype=np.int64)
            label = 0
            for start in range(self.n_nodes):
                if comp[start] >= 0:
                    continue
                comp[start] = label
                stack = [start]
                while stack:
                    r = stack.pop()
                    for q in self._indices[self._indptr[r] : self._indptr[r + 1]].tolist():
                        if comp[q] < 0:
                            comp[q] = label
                            stack.append(q)
                label += 1
            self._component = comp
        return self._component

    @property
    def n_components(self) -> int:
        return int(self.component.max()) + 1 if self.n_nodes else 0

    def entry(self, place: Any, chunk: int = 512) -> tuple[int | None, float]:
        """The nearest node (row) with a free line to ``place`` and the leg length (None, inf if none).

        For a box, the leg starts at the box point nearest to the node (0 inside the box). Nodes
        are tested nearest first, in chunks that grow from 4 to ``chunk`` (the first free one is
        usually among the nearest).
        """
        lo, hi = _place(place)
        if self.n_nodes == 0:
            return None, math.inf
        nearest = np.clip(self.positions, lo, hi)
        legs = np.linalg.norm(self.positions - nearest, axis=1)
        order = np.lexsort((np.arange(self.n_nodes), legs))
        a, size = 0, min(4, chunk)
        while a < len(order):
            rows = order[a : a + size]
            free = self.tester.free(nearest[rows], self.positions[rows])
            if free.any():
                r = int(rows[np.argmax(free)])
                return r, float(legs[r])
            a, size = a + size, min(chunk, size * 4)
        return None, math.inf

    def _shortest(self, source: int, target: int) -> tuple[float, list[int]]:
        """A* from row ``source`` to row ``target`` over the edges, guided by the straight-line
        distance to the target (scaled so that it never exceeds an edge's weight: the answer is
        the shortest path, as Dijkstra's): (length, rows on the way), or (inf, [])."""
        if self._adjacency is None:
            self._adjacency = {}
            euclid = np.linalg.norm(self.positions[self.src] - self.positions[self.dst], axis=1)
            apart = euclid > 1e-9
            self._h_scale = float(min(1.0, (self.length_m[apart] / euclid[apart]).min())) if apart.any() else 0.0
        adjacency, ptr, ind, wts = self._adjacency, self._indptr, self._indices, self._weights
        gx, gy, gz = (float(v) for v in self.positions[target])
        k, pos = self._h_scale, self.positions

        def adj(r: int) -> list[tuple[float, int]]:
            out = adjacency.get(r)
            if out is None:
                a, b = ptr[r], ptr[r + 1]
                out = adjacency[r] = list(zip(wts[a:b].tolist(), ind[a:b].tolist()))
            return out

        def h(r: int) -> float:
            x, y, z = pos[r]
            return k * math.sqrt((x - gx) ** 2 + (y - gy) ** 2 + (z - gz) ** 2)

        dist = {source: 0.0}
        pred: dict[int, int] = {}
        done: set[int] = set()
        heap = [(h(source), 0.0, source)]
        while heap:
            _f, d, r = heapq.heappop(heap)
            if r in done:
                continue
            if r == target:
                rows = [target]
                while rows[-1] != source:
                    rows.append(pred[rows[-1]])
                return d, rows[::-1]
            done.add(r)
            for w, q in adj(r):
                nd = d + w
                if nd < dist.get(q, math.inf):
                    dist[q] = nd
                    pred[q] = r
                    heapq.heappush(heap, (nd + h(q), nd, q))
        return math.inf, []

    def path(self, place_a: Any, place_b: Any) -> GraphPath:
        """Shortest walk from ``place_a`` to ``place_b`` (points or boxes) over the graph.

        Places that overlap (intersecting boxes, a point inside a box) are 0 m apart: no walk is
        needed, whichever nodes their legs would enter the graph at.
        """
        ea, la = self.entry(place_a)
        eb, lb = self.entry(place_b)
        (lo_a, hi_a), (lo_b, hi_b) = _place(place_a), _place(place_b)
        if np.all(lo_a <= hi_b) and np.all(lo_b <= hi_a):
            return GraphPath(0.0, True, ea, eb, 0.0, 0.0, 0.0, [], reason="the places overlap")
        if ea is None or eb is None:
            which = "first" if ea is None else "second"
            return GraphPath(
                math.inf, False, ea, eb, la, lb, reason=f"no pose-graph node has a free line to the {which} place"
            )
        g, rows = self._shortest(ea, eb)
        if not rows:
            return GraphPath(
                math.inf,
                False,
                ea,
                eb,
                la,
                lb,
                reason="the places enter different, unconnected parts of the pose graph",
            )
        return GraphPath(la + g + lb, True, ea, eb, la, lb, g, [int(self.node_ids[r]) for r in rows])

    def node_positions(self, node_ids: Sequence[int]) -> np.ndarray:
        """(k, 3) positions of nodes given by node id (as ``GraphPath.nodes`` lists them)."""
        row_of = {int(n): r for r, n in enumerate(self.node_ids)}
        return self.positions[[row_of[int(n)] for n in node_ids]].reshape(-1, 3)

    def path_length(self, point_a: Any, point_b: Any) -> float:
        """Path length in metres between two points (inf when unreachable)."""
        return self.path(point_a, point_b).length_m

    def point_box_length(self, point: Any, box: Any) -> float:
        return self.path(point, box).length_m

    def box_box_length(self, box_a: Any, box_b: Any) -> float:
        return self.path(box_a, box_b).length_m

    def info(self) -> dict:
        sizes = np.bincount(self.component) if self.n_nodes else np.zeros(0, dtype=np.int64)
        return {
            "n_nodes": self.n_nodes,
            "n_edges": self.n_edges,
            "n_components": self.n_components,
            "component_sizes": sorted((int(x) for x in sizes), reverse=True),
            "has_mesh": self.has_mesh,
        }


def build_pose_graph(
    viewpoints: ViewpointTable,
    mesh: Any = None,
    radius_m: float = 2.0,
    free_line_tolerance_m: float = DEFAULT_FREE_LINE_TOLERANCE_M,
) -> tuple[pa.Table, pa.Table, dict]:
    """Nodes at kept viewpoints' camera centres; edges between nodes within ``radius_m`` whose
    straight segment is free of the mesh (batched ray casts), weighted by length.

    Returns (nodes, edges, info) with info = n_nodes, n_edges, n_components, component_sizes.
    """
    if not (radius_m > 0):
        raise InputError(f"pose graph radius must be > 0 m (got {radius_m})")
    rows = np.flatnonzero(viewpoints.kept)
    positions = viewpoints.T_world_cam[rows, :3, 3]
    n = len(rows)
    if n:
        from scipy.spatial import cKDTree

        pairs = cKDTree(positions).query_pairs(radius_m, output_type="ndarray").astype(np.int64)
    else:
        pairs = np.zeros((0, 2), dtype=np.int64)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs
    tester = SegmentTester(mesh, free_line_tolerance_m)
    free = tester.free(positions[pairs[:, 0]], positions[pairs[:, 1]]) if len(pairs) else np.zeros(0, bool)
    pairs = pairs[free]
    lengths = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1) if len(pairs) else np.zeros(0)
    graph = PoseGraph(
        positions, pairs[:, 0], pairs[:, 1], lengths, viewpoint_ids=[str(v) for v in viewpoints.viewpoint_id[rows]]
    )
    nodes, edges = graph.to_tables()
    info = graph.info()
    info["has_mesh"] = tester.has_mesh
    info["radius_m"] = float(radius_m)
    info["n_blocked_pairs"] = int((~free).sum())
    return nodes, edges, info
