"""ScanNet scenes in mmdetection3d's instance-data format, and a surface built from their vertices.

A scene is given by its instance-data prefix, e.g. ``.../instance_data/scene0000_00``, naming
``PREFIX_vert_all.npy`` ((V, 6) x y z r g b, axis-aligned frame), ``PREFIX_sem_label_all.npy``
(nyu40 ids), ``PREFIX_ins_label_all.npy`` (instance ids, 0 = none) and ``PREFIX_bbox.npy``
((B, 7) centre xyz, size, nyu40 id; axis-aligned frame). Optional metadata beside it (in the
prefix's folder or the one above): ``<scene>_annotations.json`` or mmdet3d's
``scannet_infos.pkl`` with the intrinsics, the image poses and ``axis_align_matrix``.

Conventions (docs/conventions.md, "ScanNet (mmdet3d)"): image poses are camera-to-world in the *original*
ScanNet frame while vertices and boxes are in the axis-aligned frame, so the reader returns
``T_world_cam = axis_align_matrix @ cam_to_world``: every pose is in the vertices' frame. ScanNet
poses use OpenCV camera axes; intrinsics are taken as given (ScanNet's principal point is in
pixel-index units; the half-pixel difference to COLMAP's convention is ignored, as docs/conventions.md says).

The surface: the vertices have no faces, so each vertex becomes a small square splat (two
triangles) in its tangent plane, sized to its neighbour spacing so splats overlap; this mesh
blocks rays (grid-graph edges, visibility, rendering). Normals come from open3d's PCA estimate
and are oriented toward free space by visibility: from head-height positions above visible
floor, each vertex's normal is turned toward the positions that see it (majority vote); vertices
seen from nowhere take the side of their seen neighbours.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from tagmap.errors import InputError
from tagmap.evaluation.grid_graph import SceneGeometry
from tagmap.raycast import raycasting_scene
from tagmap.safe_pickle import load_numpy_pickle
from tagmap.viewpoints import Intrinsics

# mmdetection3d's 18 ScanNet detection classes and their nyu40 ids.
DETECTION_CLASSES = {
    3: "cabinet",
    4: "bed",
    5: "chair",
    6: "sofa",
    7: "table",
    8: "door",
    9: "window",
    10: "bookshelf",
    11: "picture",
    12: "counter",
    14: "desk",
    16: "curtain",
    24: "refrigerator",
    28: "showercurtrain",
    33: "toilet",
    34: "sink",
    36: "bathtub",
    39: "garbagebin",
}
NYU40_FLOOR = 2
NYU40_STRUCTURE = (1, 2, 22)  # wall, floor, ceiling
HEAD_HEIGHT_M = 1.5
SUFFIXES = ("_vert_all.npy", "_sem_label_all.npy", "_ins_label_all.npy", "_bbox.npy")


@dataclass
class PosedImage:
    path: Path
    T_world_cam: np.ndarray  # axis-aligned frame
    T_world_cam_original: np.ndarray  # ScanNet frame, as stored


@dataclass
class MMDet3DScene:
    """One ScanNet scene in the mmdet3d instance-data format (axis-aligned frame)."""

    prefix: Path
    scene_id: str
    vertices: np.ndarray  # (V, 3) float64
    colors: np.ndarray  # (V, 3) uint8
    semantic: np.ndarray  # (V,) nyu40 id
    instance: np.ndarray  # (V,) instance id, 0 = none
    boxes: np.ndarray  # (B, 6) xmin..zmax
    box_nyu40: np.ndarray  # (B,)
    box_names: list[str]
    axis_align_matrix: np.ndarray | None
    intrinsics: Intrinsics | None
    images: list[PosedImage] = field(default_factory=list)

    @cached_property
    def surface(self) -> VertexSurface:
        return VertexSurface.build(self.vertices, self.semantic == NYU40_FLOOR)

    def instance_classes(self, nyu40_names: dict[int, str]) -> dict[int, tuple[str, int]]:
        """Instance id -> (class name, nyu40 id): the majority nyu40 label of its vertices, named by
        the detection class when it is one of mmdet3d's 18, else by its nyu40 name."""
        out: dict[int, tuple[str, int]] = {}
        ids = self.instance
        valid = ids > 0
        pairs = np.stack([ids[valid], self.semantic[valid]], axis=1)
        uniq, counts = np.unique(pairs, axis=0, return_counts=True)
        order = np.lexsort((-counts, uniq[:, 0]))
        seen: set[int] = set()
        for (inst, sem), _ in zip(uniq[order], counts[order]):
            if inst in seen:
                continue
            seen.add(int(inst))
            sem = int(sem)
            name = DETECTION_CLASSES.get(sem) or nyu40_names.get(sem, f"nyu40_{sem}")
            out[int(inst)] = (name, sem)
        return out


def resolve_prefix(path: str | Path) -> Path:
    """Accept ``PREFIX`` (``.../scene0000_00``), one of its files, or a folder holding exactly one
    scene's instance data (directly or under ``instance_data/``)."""
    p = Path(path)
    for suffix in SUFFIXES:
        if p.name.endswith(suffix):
            return p.with_name(p.name[: -len(suffix)])
    if p.with_name(p.name + SUFFIXES[0]).is_file():
        return p
    for folder in (p, p / "instance_data"):
        if folder.is_dir():
            hits = sorted(folder.glob("*" + SUFFIXES[0]))
            if len(hits) == 1:
                return hits[0].with_name(hits[0].name[: -len(SUFFIXES[0])])
    raise InputError(
        f"{p}: no mmdet3d instance data here; give the prefix of PREFIX_vert_all.npy "
        f"(e.g. .../instance_data/scene0000_00)"
    )


def is_mmdet3d(path: str | Path) -> bool:
    try:
        resolve_prefix(path)
        return True
    except InputError:
        return False


def _load_npy(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: missing; an mmdet3d scene needs {', '.join('PREFIX' + s for s in SUFFIXES)}")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise InputError(f"{path}: not a readable .npy array ({exc}); re-export it") from None


def _metadata(prefix: Path, scene_id: str) -> dict | None:
    """Intrinsics, poses, axis alignment and box names from the annotations JSON or infos pickle."""
    folders = [prefix.parent, prefix.parent.parent]
    for folder in folders:
        path = folder / f"{scene_id}_annotations.json"
        if path.is_file():
            try:
                doc = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise InputError(f"{path}: not valid JSON ({exc})") from None
            return {
                "root": folder,
                "K": np.asarray(doc["color_intrinsics_4x4"], float),
                "size": tuple(doc.get("image_size_wh", (0, 0))),
                "images": [
                    (im["file"], np.asarray(im["cam_to_world_scannet_frame_4x4"], float))
                    for im in doc.get("images", [])
                ],
                "axis_align": np.asarray(doc["axis_align_matrix_4x4"], float),
                "names": [b["name"] for b in doc.get("boxes", [])],
            }
    for folder in folders:
        path = folder / "scannet_infos.pkl"
        if path.is_file():
            infos = load_numpy_pickle(path)
            for info in infos:
                if scene_id in str(info.get("pts_path", "")) or len(infos) == 1:
                    images = [
                        (str(p).replace(f"posed_images/{scene_id}/", "posed_images/"), np.asarray(T, float))
                        for p, T in zip(info.get("img_paths", []), info.get("extrinsics", []))
                    ]
                    return {
                        "root": folder,
                        "K": np.asarray(info["intrinsics"], float),
                        "size": (0, 0),
                        "images": images,
                        "axis_align": np.asarray(info["annos"]["axis_align_matrix"], float),
                        "names": [str(n) for n in info["annos"].get("name", [])],
                    }
    return None


def read_mmdet3d(path: str | Path) -> MMDet3DScene:
    """Read a scene; every image pose is moved into the axis-aligned frame of the vertices."""
    prefix = resolve_prefix(path)
    scene_id = prefix.name
    vert = _load_npy(prefix.with_name(scene_id + "_vert_all.npy"))
    sem = _load_npy(prefix.with_name(scene_id + "_sem_label_all.npy")).astype(np.int64).reshape(-1)
    ins = _load_npy(prefix.with_name(scene_id + "_ins_label_all.npy")).astype(np.int64).reshape(-1)
    bbox = _load_npy(prefix.with_name(scene_id + "_bbox.npy")).astype(np.float64).reshape(-1, 7)
    if vert.ndim != 2 or vert.shape[1] < 3 or len(sem) != len(vert) or len(ins) != len(vert):
        raise InputError(
            f"{prefix}_vert_all.npy: shape {vert.shape} does not match the label arrays "
            f"({len(sem)}, {len(ins)}); the four files must come from one scene"
        )
    colors = (
        np.clip(vert[:, 3:6], 0, 255).astype(np.uint8) if vert.shape[1] >= 6 else np.full((len(vert), 3), 128, np.uint8)
    )
    centre, size = bbox[:, :3], bbox[:, 3:6]
    boxes = np.concatenate([centre - size / 2, centre + size / 2], axis=1)
    nyu = bbox[:, 6].astype(np.int64)
    meta = _metadata(prefix, scene_id)
    names = [DETECTION_CLASSES.get(int(i), f"nyu40_{int(i)}") for i in nyu]
    axis_align, intr = None, None
    images: list[Any] = []
    if meta is not None:
        if len(meta["names"]) == len(names):
            names = list(meta["names"])
        axis_align = meta["axis_align"]
        K = meta["K"]
        w, h = meta["size"]
        images = []
        for rel, T in meta["images"]:
            img_path = meta["root"] / rel
            T_aligned = axis_align @ T
            images.append(PosedImage(img_path, T_aligned, T))
        if (not w or not h) and images and images[0].path.is_file():
            from PIL import Image

            with Image.open(images[0].path) as im:
                w, h = im.size
        if w and h:
            intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h))
    return MMDet3DScene(
        prefix, scene_id, vert[:, :3].astype(np.float64), colors, sem, ins, boxes, nyu, names, axis_align, intr, images
    )


# --- surface from labelled vertices ---------------------------------------------------------------


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, np.array([[0.0, 0, 1]]), np.array([[1.0, 0, 0]]))
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return t1, t2


def splat_mesh(vertices: np.ndarray, normals: np.ndarray, half_size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Square splats: (4V, 3) corners and (2V, 3) triangles; triangle t belongs to vertex t // 2."""
    t1, t2 = _tangent_frames(normals)
    h = half_size[:, None]
    corners = np.stack(
        [
            vertices - h * t1 - h * t2,
            vertices + h * t1 - h * t2,
            vertices + h * t1 + h * t2,
            vertices - h * t1 + h * t2,
        ],
        axis=1,
    ).reshape(-1, 3)
    base = 4 * np.arange(len(vertices))[:, None]
    tris = np.concatenate([base + np.array([[0, 1, 2]]), base + np.array([[0, 2, 3]])], axis=1).reshape(-1, 3)
    return corners, tris


@dataclass
class VertexSurface:
    """Oriented vertices, their splat mesh and the head-height positions above visible floor."""

    vertices: np.ndarray
    normals: np.ndarray
    corners: np.ndarray
    triangles: np.ndarray
    standing_points: np.ndarray  # (P, 3) head-height positions used to orient normals
    seen: np.ndarray  # (V,) bool: vertex seen from some standing point

    @property
    def geometry(self) -> SceneGeometry:
        return SceneGeometry(self.vertices, self.normals, self.corners, self.triangles)

    @cached_property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        return self.geometry.raycaster

    @classmethod
    def build(
        cls,
        vertices: np.ndarray,
        floor_mask: np.ndarray,
        spacing_m: float = 0.75,
        head_height_m: float = HEAD_HEIGHT_M,
        knn: int = 20,
    ) -> VertexSurface:
        vertices = np.asarray(vertices, dtype=np.float64)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vertices))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
        normals = np.asarray(pcd.normals).copy()
        tree = cKDTree(vertices)
        d, _ = tree.query(vertices, k=5)
        half = np.clip(d[:, 1:].mean(axis=1), 0.01, 0.06)
        corners, tris = splat_mesh(vertices, normals, half)
        scene = raycasting_scene(corners, tris)
        standing = standing_points(vertices, floor_mask, scene, spacing_m, head_height_m)
        votes = np.zeros(len(vertices))
        for p in standing:
            rays_d = vertices - p
            dist = np.linalg.norm(rays_d, axis=1)
            rays = np.concatenate([np.repeat(p[None], len(vertices), 0), rays_d / dist[:, None]], axis=1)
            ans = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
            prim = ans["primitive_ids"].numpy().astype(np.int64)
            t = ans["t_hit"].numpy()
            hit_vertex = np.where(prim >= 0, prim // 2, -1)
            visible = (hit_vertex == np.arange(len(vertices))) | (np.abs(t - dist) < 0.03)
            facing = np.einsum("ij,ij->i", normals, p - vertices)
            votes[visible] += np.sign(facing[visible]) / np.maximum(dist[visible], 0.3)
        seen = votes != 0
        normals[votes < 0] *= -1
        if seen.any() and (~seen).any():
            seen_tree = cKDTree(vertices[seen])
            _, nn = seen_tree.query(vertices[~seen], k=min(8, int(seen.sum())))
            nn = nn.reshape(int((~seen).sum()), -1)
            ref = normals[seen][nn].mean(axis=1)
            flip = np.einsum("ij,ij->i", normals[~seen], ref) < 0
            idx = np.flatnonzero(~seen)[flip]
            normals[idx] *= -1
        corners, tris = splat_mesh(vertices, normals, half)
        return cls(vertices, normals, corners, tris, standing, seen)


def standing_points(
    vertices: np.ndarray,
    floor_mask: np.ndarray,
    scene: o3d.t.geometry.RaycastingScene,
    spacing_m: float = 0.5,
    head_height_m: float = HEAD_HEIGHT_M,
) -> np.ndarray:
    """Head-height positions on an xy grid above floor vertices, kept when the ray straight down
    reaches the floor (not a bed, table or cabinet top)."""
    floor = vertices[floor_mask]
    if len(floor) == 0:
        raise InputError("the scene has no floor-labelled vertices (nyu40 id 2); cannot place viewpoints")
    floor_z = float(np.median(floor[:, 2]))
    lo, hi = floor[:, :2].min(0), floor[:, :2].max(0)
    xs = np.arange(lo[0] + spacing_m / 2, hi[0], spacing_m)
    ys = np.arange(lo[1] + spacing_m / 2, hi[1], spacing_m)
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    d, _ = cKDTree(floor[:, :2]).query(xy, k=1)
    xy = xy[d < 0.15]
    z0 = floor_z + head_height_m
    pts = np.concatenate([xy, np.full((len(xy), 1), z0)], axis=1)
    rays = np.concatenate([pts, np.tile([0.0, 0.0, -1.0], (len(pts), 1))], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return pts[np.abs(t - head_height_m) < 0.15]
