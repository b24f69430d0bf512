"""What the viewer, the top-down pictures and the exports draw, read once from a map directory.

``MapScene.open(MAP)`` loads the tag map and, lazily, the proposals (``proposals.parquet``, else
localized on first use with the map's own localization parameters), the pose graph (its tables
only: no mesh or ray casting is needed to draw it) and the mesh. The world up vector comes from
the manifest's ``conventions.world_up``; when it is unknown it is estimated (``world_up``) and the
result says how, so a command can say so in one line.

Shared drawing facts live here too: box corners and edges, frustum corners, the colour of a box
by its votes, and the reader of a ``tagmap ask --json`` file (goal and path).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError
from tagmap.mapdir import artifacts

# Frusta are drawn this deep (metres) unless a command says otherwise: a far plane of several
# metres per camera would hide the scene.
FRUSTUM_DEPTH_M = 0.3
# At most this many frusta per tag (docs/viewer.md, "Decisions taken here").
MAX_FRUSTA_PER_TAG = 200

# Box colour by votes: few votes -> pale yellow, most votes of the tag -> red.
VOTES_COLOURS = ((254, 224, 139), (253, 141, 60), (215, 25, 28))
TOP_VOTES_RGB = VOTES_COLOURS[-1]

# The 12 edges of a box whose 8 corners are numbered by bits (x: 1, y: 2, z: 4) of max-vs-min.
BOX_EDGES = np.array([(a, a | bit) for bit in (1, 2, 4) for a in range(8) if not a & bit], dtype=np.int64)


def normalise_tag(name: Any) -> str:
    """Case, underscores and runs of spaces do not matter: ``Coffee_Table`` == ``coffee  table``."""
    return " ".join(str(name).strip().lower().replace("_", " ").split())


def box_corners(box: Sequence[float]) -> np.ndarray:
    """(8, 3) corners of ``[xmin, ymin, zmin, xmax, ymax, zmax]``, numbered as ``BOX_EDGES`` expects."""
    b = np.asarray(box, dtype=np.float64).reshape(6)
    lo, hi = b[:3], b[3:]
    return np.array(
        [[hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 4 else lo[2]] for i in range(8)]
    )


def votes_rgb(votes: float, vmin: float, vmax: float) -> tuple[int, int, int]:
    """The colour of a box with ``votes`` among boxes from ``vmin`` to ``vmax`` votes (the top is red)."""
    t = 1.0 if vmax <= vmin else float(np.clip((votes - vmin) / (vmax - vmin), 0.0, 1.0))
    seg = min(int(t * (len(VOTES_COLOURS) - 1)), len(VOTES_COLOURS) - 2)
    f = t * (len(VOTES_COLOURS) - 1) - seg
    a, b = np.asarray(VOTES_COLOURS[seg], float), np.asarray(VOTES_COLOURS[seg + 1], float)
    return tuple(int(round(v)) for v in a + f * (b - a))  # type: ignore[return-value]


@dataclass(frozen=True)
class Proposal:
    """One region proposal: ``box`` is ``[xmin, ymin, zmin, xmax, ymax, zmax]`` in metres."""

    tag: str
    proposal_id: str
    votes: int
    level: float
    n_voxels: int
    box: tuple[float, ...]

    def to_json(self) -> dict:
        return {
            "tag": self.tag,
            "proposal_id": self.proposal_id,
            "box": [round(float(v), 6) for v in self.box],
            "votes": int(self.votes),
            "level": round(float(self.level), 6),
            "n_voxels": int(self.n_voxels),
        }


def proposals_from_table(table) -> dict[str, list[Proposal]]:
    """``proposals.parquet`` rows grouped by tag, each list in rank order (``tag#0`` first)."""
    out: dict[str, list[Proposal]] = {}
    if table is None or table.num_rows == 0:
        return out
    cols = {
        c: table.column(c).to_pylist()
        for c in ("tag", "proposal_id", "votes", "level", "n_voxels", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
    }
    for i, tag in enumerate(cols["tag"]):
        out.setdefault(tag, []).append(
            Proposal(
                tag,
                cols["proposal_id"][i],
                int(cols["votes"][i]),
                float(cols["level"][i]),
                int(cols["n_voxels"][i]),
                tuple(float(cols[c][i]) for c in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")),
            )
        )
    for rows in out.values():
        rows.sort(key=lambda p: _rank(p.proposal_id))
    return out


def _rank(proposal_id: str) -> int:
    try:
        return int(proposal_id.rsplit("#", 1)[1])
    except (IndexError, ValueError):
        return 1 << 30


def map_localization_params(manifest: dict | None):
    """The localization parameters the map was built with (the tool API's reading of the manifest)."""
    from tagmap.tools import _params_from_manifest

    return _params_from_manifest(manifest)


# --- world up ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WorldUp:
    """The world's up vector, whether the map records it (``known``) and where it came from."""

    vector: tuple[float, float, float]
    known: bool
    source: str

    def note(self) -> str:
        """The one line a command prints when up had to be estimated (empty when known)."""
        if self.known:
            return ""
        v = ", ".join(f"{x:+.3f}" for x in self.vector)
        return f"world up is unknown (manifest conventions.world_up); estimated [{v}] from {self.source}"


def _unit(v: Any) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        return None
    n = float(np.linalg.norm(a))
    return a / n if np.all(np.isfinite(a)) and n > 1e-9 else None


def manifest_up(manifest: dict | None) -> tuple[np.ndarray | None, str]:
    """(unit vector or None, source) from ``conventions.world_up``: ``{"vector", "source"}``,
    a bare ``[x, y, z]``, or an axis name such as ``"+z"``."""
    conv = (manifest or {}).get("conventions") if isinstance(manifest, dict) else None
    raw = conv.get("world_up") if isinstance(conv, dict) else None
    source = "manifest conventions.world_up"
    if isinstance(raw, dict):
        source = f"{source} ({raw.get('source', 'recorded')})"
        raw = raw.get("vector")
    if isinstance(raw, str):
        axes = {"x": 0, "y": 1, "z": 2}
        s = raw.strip().lower()
        sign = -1.0 if s.startswith("-") else 1.0
        s = s.lstrip("+-")
        if s in axes:
            v = np.zeros(3)
            v[axes[s]] = sign
            return v, source
        return None, source
    return (_unit(raw) if raw is not None else None), source


def estimate_up(
    T_world_cam: np.ndarray, vertices: np.ndarray | None = None, triangles: np.ndarray | None = None
) -> tuple[np.ndarray, str]:
    """Up from the cameras (OpenCV: image y points down, so a camera's up is minus its y axis;
    hand-held and robot cameras are mostly upright), refined by the mesh's horizontal surfaces
    (floor, tables, ceiling: the area-weighted normals within 25 degrees of that estimate)."""
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    est, source = None, ""
    if len(T):
        cam_up = -T[:, :3, 1]
        mean = cam_up.mean(axis=0)
        if np.linalg.norm(mean) > 0.3:
            est, source = mean / np.linalg.norm(mean), f"the mean up of {len(T)} cameras"
    if est is None:
        est, source = np.array([0.0, 0.0, 1.0]), "nothing (the cameras disagree): +z assumed"
    if vertices is not None and triangles is not None and len(triangles):
        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(triangles, dtype=np.int64)
        n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # length = 2 * area
        area = np.linalg.norm(n, axis=1)
        refined = False
        for _ in range(3):
            d = n @ est
            sel = np.abs(d) > np.cos(np.radians(25.0)) * np.maximum(area, 1e-30)
            if area[sel].sum() < 0.05 * max(area.sum(), 1e-30):
                break
            s = (n[sel] * np.sign(d[sel])[:, None]).sum(axis=0)
            if np.linalg.norm(s) < 1e-12:
                break
            est, refined = s / np.linalg.norm(s), True
        if refined:
            source += ", refined by the mesh's horizontal surfaces (floor plane)"
    return est, source


def up_basis(up: Sequence[float]) -> np.ndarray:
    """(3, 3) rows e1, e2, up: a right-handed frame whose first two axes span the floor, so that
    (p @ e1, p @ e2) is the view from above. For up = +z it is the identity."""
    u = _unit(up)
    if u is None:
        raise ValueError(f"up vector {up!r} is not a non-zero 3-vector")
    # x projected onto the floor is the first axis (the identity for +z), else y
    cand = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.95 else np.array([0.0, 1.0, 0.0])
    e1 = cand - (cand @ u) * u
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return np.stack([e1, e2, u])


# --- frusta --------------------------------------------------------------------------------------------------
def frustum_corners(viewpoints, rows: Iterable[int], depth_m: float = FRUSTUM_DEPTH_M) -> np.ndarray:
    """(k, 5, 3): camera centre, then the image corners (top-left, top-right, bottom-right,
    bottom-left) at ``depth_m`` (or the far plane, when nearer) along the optical axis."""
    rows = np.asarray(list(rows), dtype=np.int64)
    if not len(rows):
        return np.zeros((0, 5, 3))
    vt = viewpoints
    w, h = vt.width[rows].astype(float), vt.height[rows].astype(float)
    far = vt.far_m[rows].astype(float)
    d = np.where(np.isfinite(far) & (far > 0), np.minimum(far, depth_m), depth_m)
    us = np.stack([np.zeros_like(w), w, w, np.zeros_like(w)], axis=1)
    vs = np.stack([np.zeros_like(h), np.zeros_like(h), h, h], axis=1)
    x = (us - vt.cx[rows, None]) / vt.fx[rows, None] * d[:, None]
    y = (vs - vt.cy[rows, None]) / vt.fy[rows, None] * d[:, None]
    cam = np.stack([x, y, np.broadcast_to(d[:, None], x.shape)], axis=2)  # (k, 4, 3)
    T = vt.T_world_cam[rows]
    world = np.einsum("kij,kcj->kci", T[:, :3, :3], cam) + T[:, None, :3, 3]
    return np.concatenate([T[:, None, :3, 3], world], axis=1)


FRUSTUM_EDGES = np.array([(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)], dtype=np.int64)


# --- ask --json ----------------------------------------------------------------------------------------------
@dataclass
class AskResult:
    """The goal and path of a ``tagmap ask --json`` answer (both may be missing)."""

    path: Path
    query: str | None = None
    goal: dict | None = None  # tag, proposal_id, box (6), votes, point (3)
    path_points: np.ndarray | None = None
    path_length_m: float | None = None

    @property
    def goal_box(self) -> list[float] | None:
        return None if self.goal is None or self.goal.get("box") is None else list(self.goal["box"])


def _numbers(value: Any, n: int, what: str, path: Path) -> list[float]:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise InputError(
            f"{path}: {what} must be {n} finite numbers (got {value!r}); pass the output of "
            "`tagmap ask MAP QUERY --json`"
        )
    return [float(x) for x in a]


def read_ask_json(path: str | os.PathLike) -> AskResult:
    """Read ``tagmap ask --json`` output: ``{"goal": {...} | null, "path": {"length_m", "points"} | null}``."""
    from tagmap.files import read_json

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: not found; write it with `tagmap ask MAP QUERY --json > {p.name}`")
    doc = read_json(p, "pass the output of `tagmap ask MAP QUERY --json`")
    if not isinstance(doc, dict) or not ({"goal", "path"} & set(doc)):
        raise InputError(f'{p}: has no "goal" or "path"; pass the output of `tagmap ask MAP QUERY --json`')
    out = AskResult(p, query=doc.get("query") if isinstance(doc.get("query"), str) else None)
    goal = doc.get("goal")
    if goal is not None:
        if not isinstance(goal, dict):
            raise InputError(f'{p}: "goal" must be an object or null')
        g = dict(goal)
        if g.get("box") is not None:
            g["box"] = _numbers(g["box"], 6, "goal.box", p)
        if g.get("point") is not None:
            g["point"] = _numbers(g["point"], 3, "goal.point", p)
        out.goal = g
    route = doc.get("path")
    if route is not None:
        if not isinstance(route, dict) or not isinstance(route.get("points"), list):
            raise InputError(f'{p}: "path" must be null or an object with "points": [[x, y, z], ...]')
        pts = [_numbers(q, 3, f"path.points[{i}]", p) for i, q in enumerate(route["points"])]
        out.path_points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        length = route.get("length_m")
        out.path_length_m = float(length) if isinstance(length, (int, float)) else None
    return out


# --- the map ---------------------------------------------------------------------------------------------------
@dataclass
class MeshArrays:
    vertices: np.ndarray  # (n, 3) float64
    triangles: np.ndarray  # (m, 3) int64
    colors: np.ndarray | None  # (n, 3) float in [0, 1], or None
    n_triangles_original: int

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)


@dataclass
class MapScene:
    """A map directory, read for drawing."""

    map_dir: Path
    tag_map: Any
    manifest: dict | None
    _proposals: dict[str, list[Proposal]] | None = None
    _localized: dict[str, list[Proposal]] = field(default_factory=dict)
    _graph: tuple[np.ndarray, np.ndarray] | None | bool = False
    _mesh: Any = False
    _up: WorldUp | None = None

    @classmethod
    def open(cls, map_dir: str | os.PathLike) -> MapScene:
        d = Path(map_dir)
        tm = artifacts.load_map(d)
        manifest = artifacts.read_manifest(d / artifacts.MANIFEST_FILE)
        props = None
        if (d / artifacts.PROPOSALS_FILE).exists():
            props = proposals_from_table(artifacts.read_proposals(d / artifacts.PROPOSALS_FILE))
        return cls(d, tm, manifest, props)

    @property
    def name(self) -> str:
        return self.map_dir.resolve().name

    @property
    def viewpoints(self):
        return self.tag_map.viewpoints

    @property
    def has_proposals_file(self) -> bool:
        return self._proposals is not None

    def tag_counts(self) -> dict[str, int]:
        return self.tag_map.tag_counts()

    def resolve_tag(self, name: str) -> str | None:
        """The map's spelling of ``name`` (exact, else after case/space normalisation), or None."""
        if name in self.tag_map:
            return name
        want = normalise_tag(name)
        for t in self.tag_map.unique_tags():
            if normalise_tag(t) == want:
                return t
        return None

    def require_tag(self, name: str, flag: str = "--tag") -> str:
        tag = self.resolve_tag(name)
        if tag is None:
            import difflib

            near = difflib.get_close_matches(normalise_tag(name), list(self.tag_counts()), n=5, cutoff=0.0)
            raise InputError(
                f"{flag} {name!r}: not a tag of {self.map_dir / artifacts.TAGS_FILE}; "
                f"nearest tags: {', '.join(near) or '(the map has no tags)'}"
            )
        return tag

    def proposals(self, tag: str) -> list[Proposal]:
        """The tag's proposals, rank order (localized now when the map has no proposals.parquet)."""
        return self.all_proposals([tag]).get(tag, [])

    def all_proposals(self, tags: Iterable[str] | None = None, progress: bool = False) -> dict[str, list[Proposal]]:
        """Proposals of ``tags`` (default every tag seen by a kept viewpoint), localized in one
        pass for the tags not yet known when the map has no proposals.parquet."""
        want = list(self.tag_counts()) if tags is None else list(tags)
        if self._proposals is not None:
            return {t: self._proposals.get(t, []) for t in want}
        todo = [t for t in want if t not in self._localized and t in self.tag_map]
        if todo:
            from tagmap.localization import localize_all

            table = localize_all(self.tag_map, map_localization_params(self.manifest), progress=progress, tags=todo)
            found = proposals_from_table(table)
            for t in todo:
                self._localized[t] = found.get(t, [])
        return {t: self._localized.get(t, []) for t in want}

    # --- pose graph and mesh -----------------------------------------------------------------------------------
    def pose_graph(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(node positions (n, 3), edges (m, 2) as row indices) or None when the map has no graph."""
        if self._graph is False:
            tables = artifacts.read_pose_graph(self.map_dir)
            if tables is None:
                self._graph = None
            else:
                nodes, edges = tables
                ids = nodes.column("node_id").to_numpy().astype(np.int64)
                pos = (
                    np.column_stack([nodes.column(c).to_numpy() for c in ("x", "y", "z")])
                    if len(ids)
                    else np.zeros((0, 3))
                )
                row = {int(i): r for r, i in enumerate(ids)}
                src = edges.column("src").to_pylist()
                dst = edges.column("dst").to_pylist()
                pairs = [(row[s], row[t]) for s, t in zip(src, dst) if s in row and t in row]
                self._graph = (pos.astype(np.float64), np.asarray(pairs, dtype=np.int64).reshape(-1, 2))
        return self._graph  # type: ignore[return-value]

    @property
    def mesh_path(self) -> Path:
        return self.map_dir / artifacts.MESH_FILE

    def mesh(self):
        """The open3d legacy mesh, or None when the map has no (or an empty) mesh.ply."""
        if self._mesh is False:
            self._mesh = None
            if self.mesh_path.is_file():
                import open3d as o3d

                m = o3d.io.read_triangle_mesh(str(self.mesh_path))
                if len(m.triangles):
                    self._mesh = m
        return self._mesh

    def mesh_arrays(self, max_triangles: int | None = None) -> MeshArrays | None:
        """The mesh, decimated (quadric error) to at most ``max_triangles`` triangles."""
        m = self.mesh()
        if m is None:
            return None
        n0 = len(m.triangles)
        if max_triangles is not None and n0 > max_triangles:
            m = m.simplify_quadric_decimation(target_number_of_triangles=int(max_triangles))
            if len(m.triangles) > max_triangles:  # quadric decimation can stop short: cluster vertices
                voxel = _cluster_voxel(np.asarray(m.vertices), int(max_triangles))
                m = m.simplify_vertex_clustering(voxel_size=voxel)
            m.remove_unreferenced_vertices()
        colors = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
        return MeshArrays(
            np.asarray(m.vertices, dtype=np.float64),
            np.asarray(m.triangles, dtype=np.int64),
            None if colors is None or not len(colors) else colors,
            n0,
        )

    def world_up(self) -> WorldUp:
        if self._up is None:
            vec, source = manifest_up(self.manifest)
            if vec is not None:
                x, y, z = (float(v) for v in vec)
                self._up = WorldUp((x, y, z), True, source)
            else:
                vt = self.viewpoints
                m = self.mesh()
                verts = np.asarray(m.vertices) if m is not None else None
                tris = np.asarray(m.triangles) if m is not None else None
                est, source = estimate_up(vt.T_world_cam[vt.kept] if vt.kept.any() else vt.T_world_cam, verts, tris)
                x, y, z = (float(v) for v in est)
                self._up = WorldUp((x, y, z), False, source)
        return self._up

    def frusta_rows(self, tag: str, limit: int = MAX_FRUSTA_PER_TAG) -> tuple[np.ndarray, int]:
        """Rows of the kept viewpoints that saw ``tag`` (at most ``limit``: the most confident,
        else evenly spaced along the capture) and how many saw it in all."""
        obs = self.tag_map.observations(tag)
        rows, conf = obs.rows.astype(np.int64), obs.confidence
        n = len(rows)
        if n <= limit:
            return np.sort(rows), n
        if np.isfinite(conf).any():
            key = np.where(np.isfinite(conf), -conf.astype(np.float64), np.inf)
            pick = rows[np.lexsort((rows, key))[:limit]]
        else:
            order = np.sort(rows)
            pick = order[np.unique(np.linspace(0, n - 1, limit).round().astype(np.int64))]
        return np.sort(pick), n

    def surface_points(self, n: int = 200_000, seed: int = 0) -> np.ndarray | None:
        """Uniform samples of the mesh surface (large flat triangles get their share), or None."""
        samples = self.surface_samples(n, seed)
        return None if samples is None else samples[0]

    def surface_samples(self, n: int = 200_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None] | None:
        """``(points, colours in [0, 1] or None)``: uniform samples of the mesh surface with the
        mesh's vertex colours interpolated (None when the mesh has none), or None without a mesh."""
        m = self.mesh()
        if m is None:
            return None
        import open3d as o3d

        o3d.utility.random.seed(seed)
        pcd = m.sample_points_uniformly(number_of_points=int(n))
        colours = np.asarray(pcd.colors) if pcd.has_colors() else None
        return np.asarray(pcd.points), colours if colours is not None and len(colours) else None


def _cluster_voxel(vertices: np.ndarray, max_triangles: int) -> float:
    extent = np.ptp(vertices, axis=0) if len(vertices) else np.ones(3)
    area = 2 * (extent[0] * extent[1] + extent[1] * extent[2] + extent[0] * extent[2])
    return float(max(math.sqrt(max(area, 1e-6) / max(max_triangles / 2, 1)), 1e-3))
