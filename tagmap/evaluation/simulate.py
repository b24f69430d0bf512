"""Simulate viewpoints through a scene given as labelled vertices (ScanNet in mmdet3d format) and
write a label-carrying scene folder (docs/scene-format.md) that the pipeline, the labels tagger
and ``tagmap evaluate`` read.

The walk: head-height standing points (1.5 m above visible floor, on a grid; ``scannet.py``)
visited in a greedy nearest-neighbour order; at each, the camera looks around (``n_yaws``
headings, tilted ``pitch_deg`` down). Visibility is z-buffering by raycasting the vertices'
splat surface: each pixel's ray hits the nearest splat, which gives depth (z along the camera
axis), the vertex's instance id (labels) and its colour (RGB). The scene's real posed images, if
any, are added as frames with their real RGB (resized) and rendered depth/labels at their
axis-aligned poses.

``instances.json`` lists every labelled vertex instance (id = the mmdet3d instance id; class =
the detection-class name for mmdet3d's 18 classes, else the nyu40 name; kind ``object``; box =
its vertices' extent); ScanNet has no rooms. ``scene.json`` records ``gt_source``, the mmdet3d
prefix, so ``tagmap evaluate --gt SCENE_DIR`` uses the official boxes.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

from tagmap.errors import InputError
from tagmap.evaluation.ground_truth import read_nyu40_table
from tagmap.evaluation.scannet import HEAD_HEIGHT_M, MMDet3DScene, read_mmdet3d
from tagmap.scenes.scene_folder import (
    SceneInstance,
    as_box,
    check_replaceable_output,
    frame_record,
    rendering_into,
    write_cameras_json,
    write_generated_marker,
    write_instances_json,
    write_rendered_view,
)
from tagmap.viewpoints import Intrinsics

SIMULATION_VERSION = 1


def look_pose(position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes, +z world up) at ``position`` looking along ``yaw``
    (radians from +x about +z) tilted by ``pitch`` (negative looks down)."""
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, position
    return T


def walk_order(points: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Greedy nearest-neighbour tour through ``points`` (indices), from the one nearest ``start``."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    current = 0 if start is None else int(np.argmin(np.linalg.norm(points - start, axis=1)))
    order = [current]
    left = np.ones(n, dtype=bool)
    left[current] = False
    for _ in range(n - 1):
        d = np.linalg.norm(points - points[current], axis=1)
        d[~left] = np.inf
        current = int(np.argmin(d))
        order.append(current)
        left[current] = False
    return np.array(order, dtype=np.int64)


def pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions with z = 1 through the pixel centres (COLMAP
    convention: pixel (u, v) has centre (u + 0.5, v + 0.5)), so ray parameter t is the z depth."""
    u, v = np.meshgrid(np.arange(intrinsics.width) + 0.5, np.arange(intrinsics.height) + 0.5)
    d = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1)
    return d.reshape(-1, 3)


class SplatRenderer:
    """Depth, instance ids and colours of a splat surface seen from a pinhole camera."""

    def __init__(self, scene: MMDet3DScene, intrinsics: Intrinsics) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        self.raycaster = scene.surface.raycaster
        self.dirs_cam = pixel_rays(intrinsics)

    def render(self, T_world_cam: np.ndarray, max_depth_m: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        dirs = self.dirs_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, dirs.shape), dirs], axis=1).astype(np.float32)
        ans = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        depth = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(depth) & (depth <= max_depth_m) & (prim >= 0) & (prim < 2 * len(self.scene.vertices))
        vertex = np.where(hit, prim // 2, 0)
        h, w = self.intrinsics.height, self.intrinsics.width
        labels = np.where(hit, self.scene.instance[vertex], 0).astype(np.uint16).reshape(h, w)
        rgb = np.where(hit[:, None], self.scene.colors[vertex], 0).astype(np.uint8).reshape(h, w, 3)
        depth = np.where(hit, depth, 0.0).reshape(h, w)
        return rgb, depth, labels


def scene_instances(scene: MMDet3DScene) -> list[SceneInstance]:
    nyu_names, _ = read_nyu40_table()
    classes = scene.instance_classes(nyu_names)
    ids = scene.instance
    out = []
    for inst, (name, _sem) in sorted(classes.items()):
        pts = scene.vertices[ids == inst]
        box = tuple(float(v) for v in np.concatenate([pts.min(0), pts.max(0)]))
        out.append(SceneInstance(int(inst), name, "object", None, as_box(box)))
    return out


def simulate_views(
    prefix: str | os.PathLike | MMDet3DScene,
    out_dir: str | os.PathLike,
    spacing_m: float = 1.0,
    n_yaws: int = 8,
    pitch_deg: float = -20.0,
    scale: float = 0.25,
    include_real_images: bool = True,
    write_mesh: bool = True,
    progress: bool = True,
    min_valid_depth_fraction: float = 0.2,
) -> Path:
    """Write a scene folder of simulated views through an mmdet3d scene (see the module doc).

    ``prefix``: the mmdet3d prefix, or an already read scene (its surface is reused).
    ``spacing_m``: grid step of the standing points; ``scale``: image size relative to the
    dataset's colour camera (ScanNet 1296x968 -> 324x242 at 0.25). Walk frames whose rendered
    depth is valid on less than ``min_valid_depth_fraction`` of the pixels (looking out of the
    scan through a gap) are left out: the pipeline refuses frames without depth. The folder is built in a
    temporary sibling and renamed into place, so a crash leaves no half-written scene.
    """
    from tqdm import tqdm

    scene = prefix if isinstance(prefix, MMDet3DScene) else read_mmdet3d(Path(prefix))
    if n_yaws < 1 or not spacing_m > 0 or not 0 < scale <= 1:
        raise InputError("simulate-views: --yaws must be >= 1, --spacing-m > 0 and --scale in (0, 1]")
    base = scene.intrinsics or Intrinsics(1169.6, 1167.1, 646.3, 489.9, 1296, 968)
    w, h = max(16, int(round(base.width * scale))), max(16, int(round(base.height * scale)))
    intr = base.scaled(w, h)
    floor = scene.semantic == 2
    from tagmap.evaluation.scannet import standing_points

    surface = scene.surface
    points = standing_points(scene.vertices, floor, surface.raycaster, spacing_m, HEAD_HEIGHT_M)
    if len(points) == 0:
        raise InputError(f"{scene.prefix}: found no place to stand (no visible floor); cannot simulate views")
    start = scene.images[0].T_world_cam[:3, 3] if scene.images else None
    order = walk_order(points, start)
    poses = []
    for k, i in enumerate(order):
        for j in range(n_yaws):
            yaw = 2 * math.pi * (j / n_yaws) + (k % 2) * math.pi / n_yaws  # alternate offsets: more headings
            poses.append(look_pose(points[i], yaw, math.radians(pitch_deg)))
    renderer = SplatRenderer(scene, intr)
    out_dir = Path(out_dir)
    check_replaceable_output(out_dir, "simulate-views")  # never a folder it did not make
    with rendering_into(out_dir) as tmp:
        records = []
        skipped: list[str] = []
        frames: list[tuple[str, np.ndarray, Path | None]] = [(f"{i:06d}", T, None) for i, T in enumerate(poses)]
        if include_real_images:
            frames += [
                (f"real_{Path(im.path).stem}", im.T_world_cam, im.path)
                for im in scene.images
                if Path(im.path).is_file()
            ]
        for frame_id, T, real in tqdm(
            frames, desc="simulate views", unit="frame", disable=not progress, file=sys.stderr
        ):
            rgb, depth, labels = renderer.render(T)
            if real is None and (depth > 0).mean() < min_valid_depth_fraction:
                skipped.append(frame_id)
                continue
            if real is not None:
                from PIL import Image

                with Image.open(real) as im:
                    rgb = np.asarray(im.convert("RGB").resize((w, h), Image.Resampling.BILINEAR))
            write_rendered_view(tmp, frame_id, rgb, depth, labels)
            records.append(frame_record(frame_id, T, intr))
        write_cameras_json(tmp, records, depth_scale=1000.0, world_up=(0.0, 0.0, 1.0))
        write_instances_json(tmp, scene_instances(scene), [])
        if write_mesh:
            mesh = o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(surface.corners),
                o3d.utility.Vector3iVector(surface.triangles.astype(np.int32)),
            )
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(scene.colors / 255.0, 4, axis=0))
            mesh.compute_vertex_normals()
            o3d.io.write_triangle_mesh(str(tmp / "mesh.ply"), mesh, write_ascii=False)
        params = {
            "format": "tagmap-simulated-views",
            "version": SIMULATION_VERSION,
            "gt_source": str(Path(scene.prefix).resolve()),
            "scene_id": scene.scene_id,
            "standing_points": int(len(points)),
            "spacing_m": spacing_m,
            "n_yaws": n_yaws,
            "pitch_deg": pitch_deg,
            "skipped_frames_no_depth": skipped,
            "head_height_m": HEAD_HEIGHT_M,
            "width": w,
            "height": h,
            "real_images": include_real_images,
            "visibility": "raycast z-buffer of per-vertex splats (tagmap.evaluation.scannet.VertexSurface)",
        }
        (tmp / "scene.json").write_text(json.dumps(params, indent=1) + "\n")
        write_generated_marker(tmp, "simulate-views", scene_id=scene.scene_id)
    return out_dir
