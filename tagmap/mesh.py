"""Scene mesh (open3d): TSDF fusion of depth, else Poisson on SfM points.

- ``tsdf`` (frames have depth): the tensor ``VoxelBlockGrid`` integrates every depth image from
  its pose, then marching cubes extracts the surface. (The legacy ``ScalableTSDFVolume`` returns
  an EMPTY mesh in open3d 0.20, so it is not used.)
- ``poisson`` (no depth): screened Poisson reconstruction of the SfM points, with normals
  estimated from neighbours and oriented towards a camera that observed each point (a point seen
  from a camera lies on a surface facing it), then trimmed where the point support is low
  (density quantile) and cropped to the points' bounds.

An empty result is an error (``TagmapError``), never an output. The mesh is metric, in the world
frame of the poses. ``write_mesh_atomic`` writes a PLY so a crash never leaves half a file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tagmap.depth import load_depth_m
from tagmap.errors import InputError, TagmapError
from tagmap.frames import cameras_of
from tagmap.mapdir.atomic import atomic_path
from tagmap.viewpoints import Intrinsics

METHODS = ("auto", "tsdf", "poisson")
DEFAULT_VOXEL_SIZE_M = 0.03
DEFAULT_DEPTH_MAX_M = 5.0


def _o3d_intrinsic(k: Intrinsics):
    """open3d's 3x3 K: it puts pixel centres at integers, COLMAP at +0.5, hence the half-pixel shift."""
    import open3d as o3d

    return o3d.core.Tensor(np.array([[k.fx, 0, k.cx - 0.5], [0, k.fy, k.cy - 0.5], [0, 0, 1]], dtype=np.float64))


class TsdfFusion:
    """A tensor ``VoxelBlockGrid`` that integrates depth images one by one (metres, 0 = none) and
    extracts a legacy triangle mesh; what ``tsdf_mesh`` runs, callable with frames decoded
    elsewhere (``benchmarks/bench_pipeline.py`` times integration alone with it)."""

    def __init__(
        self,
        voxel_size_m: float = DEFAULT_VOXEL_SIZE_M,
        depth_max_m: float = DEFAULT_DEPTH_MAX_M,
        block_resolution: int = 8,
        block_count: int = 20000,
        trunc_voxel_multiplier: float = 4.0,
        with_color: bool = True,
    ) -> None:
        import open3d as o3d

        o3c = o3d.core
        names, channels = ["tsdf", "weight"], [[1], [1]]
        if with_color:
            names.append("color")
            channels.append([3])
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            names,
            [o3c.float32] * len(names),
            channels,
            voxel_size=float(voxel_size_m),
            block_resolution=int(block_resolution),
            block_count=int(block_count),
            device=o3c.Device("CPU:0"),
        )
        self.depth_max_m = float(depth_max_m)
        self.trunc = float(trunc_voxel_multiplier)
        self.with_color = with_color
        self.n_fused = 0

    def integrate(self, depth_m: np.ndarray, rgb: np.ndarray | None, k: Intrinsics, T_world_cam: np.ndarray) -> bool:
        """Fuse one depth image (``k``: intrinsics at its size; ``rgb``: float32 0-1 at its size);
        False when nothing lies within the cap (open3d would abort: "no block is touched")."""
        import open3d as o3d

        o3c = o3d.core
        if not np.any(depth_m > 0):
            return False
        K = _o3d_intrinsic(k)
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64)))
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_m)))
        coords = self.vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1.0, self.depth_max_m, self.trunc)
        if self.with_color and rgb is not None:
            color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))
            self.vbg.integrate(coords, depth, color, K, K, extrinsic, 1.0, self.depth_max_m, self.trunc)
        else:
            self.vbg.integrate(coords, depth, K, extrinsic, 1.0, self.depth_max_m, self.trunc)
        self.n_fused += 1
        return True

    def extract(self, weight_threshold: float = 0.5):
        """The surface as a legacy mesh (empty when nothing was fused). open3d's default weight
        threshold (3; the test is weight > threshold) drops surfaces seen by 3 frames or fewer: far
        too strict for a sparse set of views (10 frames of 7-Scenes lost ~60 % of the surface)."""
        import open3d as o3d

        if self.n_fused == 0:
            return o3d.geometry.TriangleMesh()  # build_mesh turns this into a clear error
        return self.vbg.extract_triangle_mesh(weight_threshold=float(weight_threshold)).to_legacy()


def load_fusion_frame(frame, k: Intrinsics, depth_scale: float | None, depth_max_m: float, with_color: bool = True):
    """``(depth metres, rgb float32 0-1 at the depth's size or None, intrinsics at that size)``."""
    from PIL import Image

    depth_np = load_depth_m(frame.depth_path, depth_scale, depth_max_m)
    h, w = depth_np.shape
    rgb = None
    if with_color:
        with Image.open(frame.image_path) as im:
            rgb = np.asarray(im.convert("RGB").resize((w, h), Image.Resampling.BILINEAR), dtype=np.float32) / 255.0
    return depth_np, rgb, k.scaled(w, h)


def tsdf_mesh(
    frames,
    poses: Mapping[str, np.ndarray],
    intrinsics: Mapping[str, Intrinsics],
    voxel_size_m: float = DEFAULT_VOXEL_SIZE_M,
    depth_max_m: float = DEFAULT_DEPTH_MAX_M,
    depth_scale: float | None = 1000.0,
    block_resolution: int = 8,
    block_count: int = 20000,
    trunc_voxel_multiplier: float = 4.0,
    with_color: bool = True,
    weight_threshold: float = 0.5,
    progress: bool = True,
):
    """Fuse the depth images of ``frames`` (those with a pose) into a TSDF and extract a legacy mesh.

    The next frames' depth and colour are decoded in threads while open3d integrates this one
    (``tagmap.prefetch``); at most three frames are held at a time."""
    from tagmap.prefetch import prefetched

    used = [f for f in frames if f.depth_path is not None and f.frame_id in poses and f.frame_id in intrinsics]
    if not used:
        raise TagmapError("TSDF fusion needs frames with depth images and poses; none has both")
    fusion = TsdfFusion(voxel_size_m, depth_max_m, block_resolution, block_count, trunc_voxel_multiplier, with_color)

    def load(f):
        return load_fusion_frame(f, intrinsics[f.frame_id], depth_scale, depth_max_m, with_color)

    bar = tqdm(used, desc="mesh: TSDF fusion", unit="frame", disable=not progress, leave=False)
    for f, (depth_np, rgb, k) in zip(bar, prefetched(load, used), strict=True):
        fusion.integrate(depth_np, rgb, k, poses[f.frame_id])
    return fusion.extract(weight_threshold)


POISSON_MIN_POINTS = 50


def poisson_mesh(
    points_xyz: np.ndarray,
    viewer_centers: np.ndarray,
    poisson_depth: int = 8,
    density_quantile: float = 0.05,
    knn: int = 20,
    outlier_std: float = 2.0,
    crop_margin: float = 0.05,
    colours: np.ndarray | None = None,
):
    """Poisson surface of points, normals oriented towards ``viewer_centers`` (one per point).

    viewer_centers: (N, 3) the centre of a camera that observed each point.
    colours: (N, 3) uint8 RGB of the points (SfM's): the mesh's vertex colours are interpolated
    from them, so a map without depth shows its scene in colour (viewer, top-down, exports).
    density_quantile: vertices whose Poisson density is below this quantile are removed (the
    surface Poisson invents far from any point).
    """
    import open3d as o3d

    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    views = np.asarray(viewer_centers, dtype=np.float64).reshape(-1, 3)
    if len(pts) < POISSON_MIN_POINTS:
        raise TagmapError(
            f"Poisson meshing needs at least {POISSON_MIN_POINTS} SfM points (got {len(pts)}); add depth or images"
        )
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colours is not None and len(colours) == len(pts):
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colours, dtype=np.float64).reshape(-1, 3) / 255.0)
    pcd, kept = pcd.remove_statistical_outlier(nb_neighbors=knn, std_ratio=outlier_std)
    views = views[np.asarray(kept, dtype=np.int64)]
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    normals = np.asarray(pcd.normals)
    to_view = views - np.asarray(pcd.points)
    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    pcd.normals = o3d.utility.Vector3dVector(normals)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(poisson_depth))
    densities = np.asarray(densities)
    if len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    lo, hi = np.asarray(pcd.points).min(0), np.asarray(pcd.points).max(0)
    pad = crop_margin * (hi - lo)
    mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo - pad, hi + pad))
    mesh.remove_unreferenced_vertices()
    return mesh


def build_mesh(
    frames,
    poses: Mapping[str, np.ndarray] | None = None,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    *,
    sfm=None,
    points_xyz: np.ndarray | None = None,
    viewer_centers: np.ndarray | None = None,
    points_rgb: np.ndarray | None = None,
    voxel_size_m: float = DEFAULT_VOXEL_SIZE_M,
    depth_max_m: float | None = None,
    depth_scale: float | None = None,
    method: str = "auto",
    poisson_depth: int = 8,
    density_quantile: float = 0.05,
    progress: bool = True,
):
    """The scene mesh from depth (TSDF) or SfM points (Poisson); never empty.

    frames:      ``FrameTable`` (or list of ``Frame``); poses/intrinsics default to the frames' own.
    sfm:         an ``SfmResult`` giving points and their observing frames for Poisson; or pass
                 ``points_xyz`` with ``viewer_centers`` (one camera centre per point) directly,
                 and ``points_rgb`` (uint8) to colour the Poisson mesh.
    voxel_size_m: TSDF voxel (0.02-0.04 m is sensible indoors).
    depth_max_m: depth cap for fusion (default: the table's cap, else 5 m).
    method:      "auto" (TSDF when every frame has depth, else Poisson), "tsdf", "poisson".
    """
    if method not in METHODS:
        raise InputError(f"mesh method {method!r} is unknown; use one of {', '.join(METHODS)}")
    frame_list = list(frames)
    poses, intrinsics = cameras_of(frame_list, poses, intrinsics)
    if sfm is not None:
        poses = {**sfm.poses, **poses} if poses else dict(sfm.poses)
        intrinsics = {**sfm.intrinsics, **intrinsics} if intrinsics else dict(sfm.intrinsics)
    has_depth = bool(frame_list) and all(f.depth_path is not None for f in frame_list)
    if method == "auto":
        method = "tsdf" if has_depth else "poisson"
    cap = depth_max_m if depth_max_m is not None else (getattr(frames, "depth_max_m", None) or DEFAULT_DEPTH_MAX_M)
    scale = depth_scale if depth_scale is not None else getattr(frames, "depth_scale", None)
    if method == "tsdf":
        mesh = tsdf_mesh(
            frame_list,
            poses,
            intrinsics,
            voxel_size_m=voxel_size_m,
            depth_max_m=cap,
            depth_scale=scale,
            progress=progress,
        )
    else:
        if points_xyz is None:
            if sfm is None:
                raise TagmapError("Poisson meshing needs SfM points (no depth images): pass sfm= or points_xyz=")
            points_xyz, viewer_centers, points_rgb = sfm_points_with_viewers(sfm, with_colours=True)
        elif viewer_centers is None:
            raise TagmapError("points_xyz needs viewer_centers (a camera centre per point) to orient normals")
        mesh = poisson_mesh(
            points_xyz,
            viewer_centers,
            poisson_depth=poisson_depth,
            density_quantile=density_quantile,
            colours=points_rgb,
        )
    if len(mesh.triangles) == 0:
        raise TagmapError(
            f"the {method} mesh is empty; check poses, depth scale and --depth-max-m (or give more images / depth)"
        )
    mesh.compute_vertex_normals()
    return mesh


def far_plane_mesh(poses: Mapping[str, np.ndarray], intrinsics: Mapping[str, Intrinsics], far_m: float):
    """The far-plane rectangle of every view at ``far_m`` (two triangles each, grey): the stand-in
    mesh of a posed input with neither depth nor enough triangulated points to mesh (docs/inputs.md).
    It shows where each view looks and how far it is taken to see, no more."""
    import open3d as o3d

    vertices: list[np.ndarray] = []
    triangles: list[list[int]] = []
    for fid in sorted(poses):
        K, T = intrinsics[fid], np.asarray(poses[fid], dtype=np.float64)
        corners = np.array([[0, 0], [K.width, 0], [K.width, K.height], [0, K.height]], dtype=np.float64)
        cam = np.c_[(corners[:, 0] - K.cx) / K.fx * far_m, (corners[:, 1] - K.cy) / K.fy * far_m, np.full(4, far_m)]
        base = len(vertices) * 4
        vertices.append(cam @ T[:3, :3].T + T[:3, 3])
        triangles += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.concatenate(vertices).reshape(-1, 3))
    mesh.triangles = o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32).reshape(-1, 3))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.full((len(mesh.vertices), 3), 0.6))
    mesh.compute_vertex_normals()
    return mesh


def sfm_points_with_viewers(sfm, with_colours: bool = False):
    """Per SfM point its position and the centre of the first camera observing it (points no
    kept frame observes are left out); ``with_colours`` adds the points' RGB (uint8) third."""
    centers = sfm.camera_centers()
    first = np.full(len(sfm.points_xyz), -1, dtype=np.int64)
    # First observation per point (observations are grouped by point).
    idx = np.arange(len(sfm.obs_point))[::-1]
    first[sfm.obs_point[idx]] = idx
    have = first >= 0
    viewers = np.array([centers[sfm.obs_frame[i]] for i in first[have]]).reshape(-1, 3)
    if with_colours:
        rgb = np.asarray(getattr(sfm, "points_rgb", np.zeros((0, 3))), dtype=np.uint8).reshape(-1, 3)
        return sfm.points_xyz[have], viewers, rgb[have] if len(rgb) == len(have) else None
    return sfm.points_xyz[have], viewers


def write_mesh_atomic(mesh, path: str | os.PathLike) -> Path:
    """Write a triangle mesh as binary PLY atomically (refuses an empty mesh)."""
    import open3d as o3d

    if len(mesh.triangles) == 0:
        raise TagmapError(f"{path}: refusing to write an empty mesh")
    final = Path(path)
    with atomic_path(final, suffix=".ply") as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise TagmapError(f"{final}: open3d could not write the mesh; check the folder is writable")
    return final


def read_mesh(path: str | os.PathLike):
    """Read a triangle mesh; a missing or empty file is an ``InputError``."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: mesh not found; re-run the mesh stage")
    mesh = o3d.io.read_triangle_mesh(str(p))
    if len(mesh.triangles) == 0:
        raise InputError(f"{p}: mesh has no triangles; re-run the mesh stage or replace the file")
    return mesh
