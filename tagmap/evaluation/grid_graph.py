"""The grid graph of a scene: free-space nodes at a fixed spacing joined by collision-free edges.

Paper, appendix "Grid Graph Construction": nodes on a 0.5 m grid spanning the scene geometry are
kept when they lie inside the scene - the mean distance to their nearest geometry vertices is at
most 2 m and they lie on the inner side of those vertices' normals. Grid neighbours are joined
when the straight segment between them does not hit the mesh. Shortest paths on this graph
approximate how far an agent travels between two places (P2E / E2P in ``metrics.py``).

Every choice the paper leaves open is a parameter of ``build_grid_graph`` (and a field of
``protocol.EvalProtocol``): the lattice origin, 6- or 26-connectivity, hop-count or Euclidean
edge lengths, the inside rule (the authors' code: the share of the k nearest vertices with a
non-negative dot product must exceed a fraction; this project's earlier rule: the mean dot
product must exceed 1 mm), pruning to the largest component, and the free-line tolerance.

Normals here point into free space (the side a camera sees the surface from), which is how the
procedural generator writes its mesh (``docs/scene-format.md``) and how the ScanNet surface is
oriented (``scannet.py``). Collision checks are batched through one open3d ``RaycastingScene``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from itertools import product

import numpy as np
import open3d as o3d
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from tagmap.raycast import raycasting_scene, segments_free

DEFAULT_SPACING_M = 0.5
DEFAULT_MAX_MEAN_DISTANCE_M = 2.0
DEFAULT_K_NEIGHBORS = 16
# A segment counts as blocked when the mesh is hit this much before its end: endpoints may lie on
# a surface (the nearest point of an object box touches the object).
DEFAULT_HIT_TOLERANCE_M = 0.02
LATTICE_ORIGINS = ("centred", "min_corner")
EDGE_LENGTHS = ("euclidean", "hops")
INSIDE_RULES = ("mean_dot", "fraction")


@dataclass
class SceneGeometry:
    """Ground-truth geometry of a scene.

    vertices:  (V, 3) points on the surfaces (mesh vertices or dense surface samples), metres.
    normals:   (V, 3) unit normals pointing into free space.
    mesh_vertices, triangles: the triangle mesh that blocks lines of sight (may differ from the
               sample points: a procedural mesh has few, large triangles).
    """

    vertices: np.ndarray
    normals: np.ndarray
    mesh_vertices: np.ndarray
    triangles: np.ndarray

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.normals = np.asarray(self.normals, dtype=np.float64).reshape(-1, 3)
        self.mesh_vertices = np.asarray(self.mesh_vertices, dtype=np.float32).reshape(-1, 3)
        self.triangles = np.asarray(self.triangles, dtype=np.uint32).reshape(-1, 3)
        if len(self.vertices) != len(self.normals):
            raise ValueError("vertices and normals differ in length")
        if len(self.vertices) == 0 or len(self.triangles) == 0:
            raise ValueError("scene geometry has no vertices or no triangles")

    @classmethod
    def from_mesh(
        cls,
        mesh: o3d.geometry.TriangleMesh,
        samples_per_m2: float = 400.0,
        min_samples: int = 20000,
        max_samples: int = 2_000_000,
        seed: int = 0,
    ) -> SceneGeometry:
        """Sample a triangle mesh densely (large flat triangles have no interior vertices) and
        take the sample normals from the triangles (their winding must face free space)."""
        mesh = o3d.geometry.TriangleMesh(mesh)
        mesh.compute_triangle_normals()
        area = float(mesh.get_surface_area())
        n = int(np.clip(area * samples_per_m2, min_samples, max_samples))
        o3d.utility.random.seed(seed)
        pcd = mesh.sample_points_uniformly(number_of_points=n, use_triangle_normal=True)
        return cls(
            np.asarray(pcd.points), np.asarray(pcd.normals), np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        )

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @cached_property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        return raycasting_scene(self.mesh_vertices, self.triangles)

    @cached_property
    def kdtree(self) -> cKDTree:
        return cKDTree(self.vertices)

    def segments_free(
        self, a: np.ndarray, b: np.ndarray, tolerance_m: float = DEFAULT_HIT_TOLERANCE_M, batch: int = 1_000_000
    ) -> np.ndarray:
        """Per segment a[i] -> b[i], True when the mesh is not hit before ``b`` (minus a tolerance)."""
        return segments_free(self.raycaster, a, b, end_tolerance_m=tolerance_m, batch=batch)


@dataclass
class GridGraph:
    """Free-space nodes (N, 3) and a symmetric sparse adjacency (N x N) of edge lengths in metres.

    ``line_end_tolerance_m``: how far before its end a hit still leaves a line free (node-to-box
    lines of the assignment use it too). ``key``: the settings it was built with (protocol check).
    """

    nodes: np.ndarray
    adjacency: sp.csr_matrix
    spacing: float
    geometry: SceneGeometry | None = field(default=None, repr=False)
    line_end_tolerance_m: float = DEFAULT_HIT_TOLERANCE_M
    key: tuple | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def n_edges(self) -> int:
        return int(self.adjacency.nnz // 2)

    def segments_free(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Line-of-sight test against the scene mesh (all free when the graph has no geometry)."""
        if self.geometry is None:
            return np.ones(len(np.asarray(a).reshape(-1, 3)), dtype=bool)
        return self.geometry.segments_free(a, b, tolerance_m=self.line_end_tolerance_m)

    def subgraph(self, keep: np.ndarray) -> GridGraph:
        """The graph on the nodes where ``keep`` (bool mask) is True, renumbered in order."""
        idx = np.flatnonzero(keep)
        return GridGraph(
            self.nodes[idx],
            self.adjacency[idx][:, idx].tocsr(),
            self.spacing,
            self.geometry,
            self.line_end_tolerance_m,
            self.key,
        )

    @classmethod
    def from_edges(
        cls,
        nodes: np.ndarray,
        edges: np.ndarray,
        lengths: np.ndarray | float | None = None,
        spacing: float = DEFAULT_SPACING_M,
        geometry: SceneGeometry | None = None,
        line_end_tolerance_m: float = DEFAULT_HIT_TOLERANCE_M,
    ) -> GridGraph:
        """A graph from explicit undirected edges (i, j); lengths default to Euclidean distances
        (a scalar gives every edge that length: hop counts times the spacing)."""
        nodes = np.asarray(nodes, dtype=np.float64).reshape(-1, 3)
        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        if lengths is None:
            lengths = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
        lengths = np.broadcast_to(np.asarray(lengths, dtype=np.float64), (len(edges),))
        n = len(nodes)
        rows = np.concatenate([edges[:, 0], edges[:, 1]])
        cols = np.concatenate([edges[:, 1], edges[:, 0]])
        vals = np.concatenate([lengths, lengths]).astype(np.float64)
        adjacency = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
        return cls(nodes, adjacency, spacing, geometry, line_end_tolerance_m)


def grid_points(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Points of a regular grid covering [lo, hi], centred so the margin is equal on both sides.

    Returns the (N, 3) points in C order of the (nx, ny, nz) index grid, and that shape."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    counts = np.floor((hi - lo) / spacing).astype(int) + 1
    origin = lo + ((hi - lo) - (counts - 1) * spacing) / 2.0
    axes = [origin[i] + spacing * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid, (int(counts[0]), int(counts[1]), int(counts[2]))


def lattice_points(
    lo: np.ndarray, hi: np.ndarray, spacing: float, outer_pad: float = 0.1
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The authors' lattice: anchored at ``lo - outer_pad``, ``ceil((hi - lo + 2 pad) / spacing)``
    points per axis (the last may stop short of ``hi + pad``), C order of the index grid."""
    lo = np.asarray(lo, float) - outer_pad
    hi = np.asarray(hi, float) + outer_pad
    counts = np.maximum(np.ceil((hi - lo) / spacing).astype(int), 1)
    axes = [lo[i] + spacing * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid, (int(counts[0]), int(counts[1]), int(counts[2]))


def _nearest_vertices(points: np.ndarray, geometry: SceneGeometry, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, distances (N, k), dot products (N, k) of (point - vertex) with the vertex normal)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    k = min(k, len(geometry.vertices))
    dist, idx = geometry.kdtree.query(points, k=k)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    offsets = points[:, None, :] - geometry.vertices[idx]
    return points, dist, np.einsum("nkd,nkd->nk", offsets, geometry.normals[idx])


def inside_scene(
    points: np.ndarray,
    geometry: SceneGeometry,
    k: int = DEFAULT_K_NEIGHBORS,
    max_mean_distance_m: float = DEFAULT_MAX_MEAN_DISTANCE_M,
    min_side_m: float = 1e-3,
) -> np.ndarray:
    """The InsideScene test with the mean-dot rule (protocol ``tagmap``), vectorised over points.

    A point is inside when the mean distance to its ``k`` nearest geometry vertices is at most
    ``max_mean_distance_m`` and the mean of (point - vertex) . normal over them is above
    ``min_side_m`` (1 mm), i.e. it lies on the free-space side of the nearby surface; a point on
    the surface itself is not inside."""
    points, dist, dots = _nearest_vertices(points, geometry, k)
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    return (dist.mean(axis=1) <= max_mean_distance_m) & (dots.mean(axis=1) > min_side_m)


def inside_scene_fraction(
    points: np.ndarray,
    geometry: SceneGeometry,
    k: int = 10,
    max_mean_distance_m: float = DEFAULT_MAX_MEAN_DISTANCE_M,
    min_fraction: float = 0.0,
) -> np.ndarray:
    """The InsideScene test of the authors' code (protocol ``authors``).

    A point is inside when the mean distance to its ``k`` nearest vertices is at most
    ``max_mean_distance_m`` (inclusive) and the share of those vertices with
    (point - vertex) . normal >= 0 is above ``min_fraction`` (strict). The authors' lattice
    config uses k = 10, 2.0 m and 0.0, i.e. at least one of the 10 vertices faces the point (the
    function's own defaults, 5 / 1.0 m / 0.2, are not what the evaluation ran)."""
    points, dist, dots = _nearest_vertices(points, geometry, k)
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    return (dist.mean(axis=1) <= max_mean_distance_m) & ((dots >= 0.0).mean(axis=1) > min_fraction)


def _neighbour_offsets(connectivity: int) -> np.ndarray:
    """Half of the neighbour offsets (each undirected edge once): 6- or 26-connectivity."""
    if connectivity == 6:
        return np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    if connectivity == 26:
        offs = [o for o in product((-1, 0, 1), repeat=3) if o > (0, 0, 0)]
        return np.array(offs)
    raise ValueError("connectivity must be 6 or 26")


def build_grid_graph(
    geometry: SceneGeometry,
    spacing: float = DEFAULT_SPACING_M,
    k: int = DEFAULT_K_NEIGHBORS,
    max_mean_distance_m: float = DEFAULT_MAX_MEAN_DISTANCE_M,
    connectivity: int = 26,
    within_boxes: np.ndarray | None = None,
    largest_component: bool = True,
    edge_length: str = "euclidean",
    inside_rule: str = "mean_dot",
    min_mean_dot_m: float = 1e-3,
    min_fraction: float = 0.0,
    lattice_origin: str = "centred",
    outer_pad_m: float = 0.1,
    line_end_tolerance_m: float = DEFAULT_HIT_TOLERANCE_M,
) -> GridGraph:
    """Algorithm "Scene Grid Graph Generation" of the paper.

    The defaults are protocol ``tagmap``; ``protocol.AUTHORS`` lists the authors' values.
    ``connectivity`` 26 (default) joins diagonal neighbours too, so path lengths approximate
    Euclidean distances in free space instead of Manhattan ones; 6 is the axis-only grid.
    ``edge_length``: ``"euclidean"`` (each edge its length) or ``"hops"`` (every edge the
    spacing: a path is its hop count times the spacing, as the authors' graph measures it).
    ``inside_rule``: ``"mean_dot"`` (``inside_scene``) or ``"fraction"``
    (``inside_scene_fraction``), with ``k`` nearest vertices and ``max_mean_distance_m``.
    ``lattice_origin``: ``"centred"`` (``grid_points``) or ``"min_corner"`` (``lattice_points``).
    ``within_boxes`` (M, 6), optional: keep only nodes inside at least one of these boxes (for
    procedural apartments, the rooms' boxes: their mesh is closed, and the outside of the outer
    walls, which faces away from the rooms, would otherwise also pass the normal test).
    ``largest_component`` (default): keep only the largest connected set of nodes, the space an
    agent moves in. Nodes that pass the local inside test but are sealed off (inside furniture
    that stands against a wall, whose nearest samples are the wall's) would otherwise make every
    label that holds one unreachable (E2P = inf).
    ``line_end_tolerance_m``: an edge is blocked when the mesh is hit more than this before its end.
    """
    if edge_length not in EDGE_LENGTHS:
        raise ValueError(f"edge_length must be one of {EDGE_LENGTHS}")
    if inside_rule not in INSIDE_RULES:
        raise ValueError(f"inside_rule must be one of {INSIDE_RULES}")
    if lattice_origin not in LATTICE_ORIGINS:
        raise ValueError(f"lattice_origin must be one of {LATTICE_ORIGINS}")
    lo, hi = geometry.bounds
    if lattice_origin == "centred":
        points, shape = grid_points(lo, hi, spacing)
    else:
        points, shape = lattice_points(lo, hi, spacing, outer_pad_m)
    if inside_rule == "mean_dot":
        keep = inside_scene(points, geometry, k=k, max_mean_distance_m=max_mean_distance_m, min_side_m=min_mean_dot_m)
    else:
        keep = inside_scene_fraction(
            points, geometry, k=k, max_mean_distance_m=max_mean_distance_m, min_fraction=min_fraction
        )
    if within_boxes is not None and len(within_boxes):
        boxes = np.asarray(within_boxes, dtype=np.float64).reshape(-1, 6)
        inside = (points[:, None, :] >= boxes[None, :, :3]) & (points[:, None, :] <= boxes[None, :, 3:])
        in_any = np.any(np.all(inside, axis=2), axis=1)
        keep &= in_any
    grid_index = np.full(len(points), -1, dtype=np.int64)
    grid_index[keep] = np.arange(int(keep.sum()))
    nodes = points[keep]
    ijk = np.stack(np.unravel_index(np.flatnonzero(keep), shape), axis=1)
    src_list, dst_list = [], []
    dims = np.array(shape)
    for off in _neighbour_offsets(connectivity):
        nb = ijk + off
        valid = ((nb >= 0) & (nb < dims)).all(axis=1)
        nb_flat = np.ravel_multi_index(nb[valid].T, shape)
        dst = grid_index[nb_flat]
        src = np.flatnonzero(valid)
        has = dst >= 0
        src_list.append(src[has])
        dst_list.append(dst[has])
    src = np.concatenate(src_list) if src_list else np.zeros(0, np.int64)
    dst = np.concatenate(dst_list) if dst_list else np.zeros(0, np.int64)
    free = (
        geometry.segments_free(nodes[src], nodes[dst], tolerance_m=line_end_tolerance_m)
        if len(src)
        else np.zeros(0, bool)
    )
    edges = np.stack([src[free], dst[free]], axis=1)
    lengths = float(spacing) if edge_length == "hops" else None
    graph = GridGraph.from_edges(
        nodes, edges, lengths, spacing=spacing, geometry=geometry, line_end_tolerance_m=line_end_tolerance_m
    )
    if largest_component and len(nodes):
        graph = graph.subgraph(_largest_component(graph))
    return graph


def _largest_component(graph: GridGraph) -> np.ndarray:
    _, labels = connected_components(graph.adjacency, directed=False)
    return labels == np.argmax(np.bincount(labels))
