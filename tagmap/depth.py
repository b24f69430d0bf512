"""Depth images and per-viewpoint depth statistics.

Depth is metres along the camera z axis; 0 or NaN is invalid (docs/conventions.md). A viewpoint's
statistics (mean, median, 80th percentile of valid depth) come from the first source available:

1. ``sensor``: its depth image;
2. ``mesh_raycast``: the mesh rendered from its pose with open3d's ``RaycastingScene``;
3. ``sfm_points``: the camera-frame depths of the SfM points it observes.

The far plane of a viewpoint is its 80th percentile (the paper's choice), capped by
``far_cap_m`` (outdoor sets have huge depths). A posed input without depth whose frame sees too
few triangulated points (ScanNet's three mmdet3d images) has no depth at all: its far plane is
``DEFAULT_FAR_M`` (3 m, the far plane of the core benchmark's cameras, a typical room depth)
and its source ``default_far`` (recorded per viewpoint and in the manifest's ``depth.sources``;
the depth filter keeps such views: it has nothing to judge). Pipeline stage 4 uses these numbers for the depth
filter (drop views whose mean or median is under 0.6 m).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from tagmap.errors import InputError, TagmapError
from tagmap.frames import cameras_of
from tagmap.imaging import read_depth_raw
from tagmap.raycast import raycasting_scene
from tagmap.viewpoints import Intrinsics

DEFAULT_FAR_CAP_M = 10.0
DEFAULT_FAR_M = 3.0  # far plane of a view whose depth is unknown (no sensor, mesh or points)
SOURCES = ("sensor", "mesh_raycast", "sfm_points", "default_far", "none")


def load_depth_m(path: str | Path, depth_scale: float | None = 1000.0, depth_max_m: float | None = None) -> np.ndarray:
    """Read a depth image as float32 metres (invalid = 0), decoded by ``imaging.read_depth_raw``.

    Every stored value is divided by ``depth_scale`` (stored units per metre: 1000 for millimetre
    PNGs, 1.0 for float images in metres; ``default_depth_scale`` picks the natural one), so an
    explicit user scale applies to float files too. NaN, inf, negative values and depths beyond
    ``depth_max_m`` become 0.
    """
    p = Path(path)
    scale = 1000.0 if depth_scale is None else float(depth_scale)
    if not p.is_file():
        raise InputError(f"{p}: depth image not found; check the depth folder or drop --depth")
    raw, _ = read_depth_raw(p)
    with np.errstate(invalid="ignore"):
        depth = raw.astype(np.float32) / np.float32(scale)
        bad = ~np.isfinite(depth) | (depth < 0)
        if depth_max_m is not None:
            bad |= depth > depth_max_m
    depth[bad] = 0.0
    return depth


def default_depth_scale(path: str | Path) -> float:
    """The natural depth scale of a file: 1 for float images (metres), 1000 for integer ones (mm)."""
    p = Path(path)
    try:
        if p.suffix.lower() == ".npy":
            kind = np.load(p, mmap_mode="r", allow_pickle=False).dtype.kind
        else:
            with Image.open(p) as im:
                kind = "f" if im.mode == "F" else "u"
    except Exception:
        return 1000.0  # unreadable: validation reports it with the file named
    return 1.0 if kind == "f" else 1000.0


HOLE_RULES = ("ignore", "count")


def depth_statistics(depth_m: np.ndarray, holes: str = "ignore") -> dict[str, float]:
    """Mean, median, 80th percentile of the valid (finite, > 0) depths, and the valid fraction.

    ``holes="count"`` (the authors' code, issue 13): zero-depth pixels (holes) enter the
    statistics as 0 m (NaN / inf still do not), which shortens far planes and drops more frames at
    the depth filter. With no valid pixel the statistics are NaN and ``valid_fraction`` is 0.
    """
    if holes not in HOLE_RULES:
        raise ValueError(f"holes must be one of {HOLE_RULES} (got {holes!r})")
    d = np.asarray(depth_m, dtype=np.float64).reshape(-1)
    finite = d[np.isfinite(d)]
    valid = finite[finite > 0]
    frac = float(valid.size / d.size) if d.size else 0.0
    if holes == "count" and valid.size:
        valid = np.maximum(finite, 0.0)
    if valid.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p80": float("nan"), "valid_fraction": frac}
    return {
        "mean": float(valid.mean()),
        "median": float(np.median(valid)),
        "p80": float(np.percentile(valid, 80)),
        "valid_fraction": frac,
    }


@dataclass
class ViewDepthStats:
    """Depth statistics of one viewpoint and where they came from."""

    frame_id: str
    mean: float
    median: float
    p80: float
    valid_fraction: float
    source: str  # one of SOURCES
    far_m: float  # p80 capped by far_cap_m (NaN when no depth at all)
    depth_grid: bytes | None = None  # surface grid (tagmap.surface) of a depth image, else None

    def to_dict(self) -> dict:
        return dict(vars(self))


def camera_depths(points_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """z (metres along the optical axis) of world points in a camera with pose ``T_world_cam``."""
    T_cam_world = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    return pts @ T_cam_world[2, :3] + T_cam_world[2, 3]


def raycast_depth(scene, T_world_cam: np.ndarray, intrinsics: Intrinsics, max_width: int = 160) -> np.ndarray:
    """z-depth image (metres, 0 = no hit) of an open3d ``RaycastingScene`` seen from a camera.

    Renders at a reduced resolution (at most ``max_width`` pixels wide, same aspect ratio):
    statistics need no more, and it keeps 200 views fast.
    """
    import open3d as o3d

    w = min(int(intrinsics.width), int(max_width))
    h = max(1, int(round(intrinsics.height * w / intrinsics.width)))
    k = intrinsics.scaled(w, h)
    # Pixel centres in COLMAP's convention: pixel (u, v) has its centre at (u + 0.5, v + 0.5).
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dirs_cam = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu)], axis=-1)
    T = np.asarray(T_world_cam, dtype=np.float64)
    dirs_world = dirs_cam @ T[:3, :3].T
    origins = np.broadcast_to(T[:3, 3], dirs_world.shape)
    rays = np.concatenate([origins, dirs_world], axis=-1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    # Directions have unit z in the camera frame, so the ray parameter is the z-depth.
    t = hit["t_hit"].numpy().astype(np.float32)
    t[~np.isfinite(t)] = 0.0
    return t


def make_raycasting_scene(mesh):
    """An open3d RaycastingScene holding a legacy or tensor triangle mesh."""
    import open3d as o3d

    if isinstance(mesh, o3d.t.geometry.TriangleMesh):
        verts, tris = mesh.vertex.positions.numpy(), mesh.triangle.indices.numpy()
    else:
        verts, tris = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(tris) == 0:
        raise TagmapError("the mesh has no triangles: cannot raycast depth statistics from it")
    return raycasting_scene(verts, tris)


def viewpoint_depth_stats(
    frames,
    poses: Mapping[str, np.ndarray] | None = None,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    mesh=None,
    sfm_points: Mapping[str, np.ndarray] | None = None,
    *,
    depth_scale: float | None = None,
    depth_max_m: float | None = None,
    far_cap_m: float = DEFAULT_FAR_CAP_M,
    raycast_width: int = 160,
    progress: bool = True,
    grid_layout=None,
    holes: str = "ignore",
) -> dict[str, ViewDepthStats]:
    """Per-frame depth statistics, from sensor depth, else a mesh raycast, else SfM points.

    frames:      a ``FrameTable`` (or a list of ``Frame``).
    poses:       camera-to-world per frame id (default: the frames' own poses).
    intrinsics:  per frame id (default: the frames' own intrinsics); needed for raycasts.
    mesh:        open3d triangle mesh in the same metric world frame, or None.
    sfm_points:  per frame id, the (N, 3) world points the frame observes (``SfmResult.points_by_frame()``).
    grid_layout: a ``tagmap.surface.GridLayout``: store a surface grid for every frame whose depth
                 is an image (sensor or mesh raycast; never SfM points), or None for none.
    holes:       ``depth_statistics``'s rule for zero-depth pixels ("ignore" or "count").
    Frames without a pose are skipped unless they have sensor depth.
    """
    frame_list = list(frames)
    scale = depth_scale if depth_scale is not None else getattr(frames, "depth_scale", None)
    cap = depth_max_m if depth_max_m is not None else getattr(frames, "depth_max_m", None)
    poses, intrinsics = cameras_of(frame_list, poses, intrinsics)
    from tagmap.prefetch import prefetched

    scene = make_raycasting_scene(mesh) if mesh is not None else None
    out: dict[str, ViewDepthStats] = {}
    bar = tqdm(frame_list, desc="depth statistics", unit="view", disable=not progress, leave=False)
    sensor = prefetched(lambda f: None if f.depth_path is None else load_depth_m(f.depth_path, scale, cap), frame_list)
    for f, sensor_depth in zip(bar, sensor, strict=True):  # depth images decode ahead, in threads
        fid = f.frame_id
        source, depth_values = "none", None
        if sensor_depth is not None:
            source, depth_values = "sensor", sensor_depth
        elif scene is not None and fid in poses and fid in intrinsics:
            source, depth_values = "mesh_raycast", raycast_depth(scene, poses[fid], intrinsics[fid], raycast_width)
        elif sfm_points is not None and fid in poses and fid in sfm_points and len(sfm_points[fid]):
            source, depth_values = "sfm_points", camera_depths(sfm_points[fid], poses[fid])
        image = source in ("sensor", "mesh_raycast")  # holes exist only in depth images
        stats = depth_statistics(
            depth_values if depth_values is not None else np.zeros(0), holes if image else "ignore"
        )
        if depth_values is not None and stats["valid_fraction"] == 0.0 and source != "sensor":
            source = "none"
        far = min(stats["p80"], far_cap_m) if np.isfinite(stats["p80"]) else float("nan")
        grid = None
        if grid_layout is not None and image and stats["valid_fraction"] > 0:
            from tagmap.surface import encode_depth_grid

            grid = encode_depth_grid(np.asarray(depth_values), grid_layout)
        out[fid] = ViewDepthStats(
            fid, stats["mean"], stats["median"], stats["p80"], stats["valid_fraction"], source, far, grid
        )
    return out
