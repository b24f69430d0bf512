"""Small map directories whose answers are known by hand, for the viewer, top-down, export and
find / catalog tests: a 6 m x 4 m room (floor, four walls, a table) seen by 12 cameras on an
ellipse, proposals written by hand, a real pose graph built over the mesh, and small images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
from viewpoint_helpers import viewpoint_table

from tagmap.mapdir import artifacts
from tagmap.tag_map import TagMap
from tagmap.viewpoints import ViewpointTable, look_at

PROPOSALS = {
    "chair": [("chair#0", 8, (4.0, 2.6, 0.0, 4.6, 3.2, 0.9)), ("chair#1", 2, (1.0, 1.0, 0.0, 1.6, 1.6, 0.9))],
    "coffee table": [("coffee table#0", 6, (2.5, 1.5, 0.0, 3.5, 2.5, 0.75))],
    "sofa": [("sofa#0", 5, (4.0, 0.3, 0.0, 5.8, 1.1, 0.8))],
}
TAG_VIEWS = {"chair": range(0, 8), "coffee table": range(2, 10), "sofa": range(5, 12), "window": range(0, 4)}
N_VIEWS = 12
MESH_RGB = (0.55, 0.62, 0.70)  # blue-grey: nothing red in the mesh


def room_mesh(subdivisions: int = 4):
    """Floor, four walls 2.5 m high and a table, as one open3d legacy mesh (many small triangles)."""
    import open3d as o3d

    parts = [
        ((6.0, 4.0, 0.02), (0.0, 0.0, -0.02)),
        ((6.0, 0.1, 2.5), (0.0, -0.1, 0.0)),
        ((6.0, 0.1, 2.5), (0.0, 4.0, 0.0)),
        ((0.1, 4.0, 2.5), (-0.1, 0.0, 0.0)),
        ((0.1, 4.0, 2.5), (6.0, 0.0, 0.0)),
        ((1.0, 1.0, 0.75), (2.5, 1.5, 0.0)),
    ]
    mesh = o3d.geometry.TriangleMesh()
    for size, origin in parts:
        box = o3d.geometry.TriangleMesh.create_box(*size)
        box.translate(origin)
        mesh += box
    if subdivisions:
        mesh = mesh.subdivide_midpoint(number_of_iterations=subdivisions)
    mesh.paint_uniform_color(MESH_RGB)
    return mesh


def room_viewpoints(
    rotation: np.ndarray | None = None, pitch_deg: float = 15.0, n: int = N_VIEWS, image_dir: str = "images"
) -> ViewpointTable:
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([3.0 + 2.0 * np.cos(a), 2.0 + 1.2 * np.sin(a), 1.4])
        horiz = np.array([3.0, 2.0, 1.4]) - c
        horiz /= np.linalg.norm(horiz)
        fwd = horiz * np.cos(np.radians(pitch_deg)) - np.array([0, 0, 1.0]) * np.sin(np.radians(pitch_deg))
        T = look_at(c, fwd)
        if rotation is not None:
            R = np.eye(4)
            R[:3, :3] = rotation
            T = R @ T
        poses.append(T)
    path = image_dir + "/v{i}.png"
    return viewpoint_table(poses, fx=160.0, width=160, height=120, depth_mean=2.0, depth_p80=3.0, image_path=path)


def proposals_table(proposals: dict = PROPOSALS) -> pa.Table:
    cols = {
        k: []
        for k in ("tag", "proposal_id", "votes", "level", "n_voxels", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
    }
    for tag, rows in proposals.items():
        for pid, votes, box in rows:
            cols["tag"].append(tag)
            cols["proposal_id"].append(pid)
            cols["votes"].append(votes)
            cols["level"].append(0.5)
            cols["n_voxels"].append(20)
            for c, v in zip(("xmin", "ymin", "zmin", "xmax", "ymax", "zmax"), box):
                cols[c].append(float(v))
    return pa.table(cols)


def make_room_map(
    d: Path,
    rotation: np.ndarray | None = None,
    up_known: bool = True,
    with_proposals: bool = True,
    with_graph: bool = True,
    with_mesh: bool = True,
    with_images: bool = True,
    missing_image: int | None = 11,
    tag_views: dict | None = None,
    manifest: bool = True,
    proposals: dict = PROPOSALS,
) -> Path:
    """Write the room map into ``d``; ``rotation`` turns the whole world (then up is unknown)."""
    import open3d as o3d

    d.mkdir(parents=True, exist_ok=True)
    vt = room_viewpoints(rotation)
    views = TAG_VIEWS if tag_views is None else tag_views
    tm = TagMap.from_dict(vt, {t: [f"v{i}" for i in rows] for t, rows in views.items()})
    up = (
        {"vector": [0.0, 0.0, 1.0], "source": "test: ground truth"}
        if (up_known and rotation is None)
        else {"vector": None, "source": "SfM frame (up unknown)"}
    )
    conventions = dict(artifacts.CONVENTIONS, world_up=up)
    artifacts.save_map(d, tm, artifacts.build_manifest(conventions=conventions) if manifest else None)
    mesh = room_mesh()
    if rotation is not None:
        mesh.rotate(rotation, center=(0, 0, 0))
    if with_mesh:
        o3d.io.write_triangle_mesh(str(d / artifacts.MESH_FILE), mesh)
    if with_proposals:
        artifacts.write_proposals(d / artifacts.PROPOSALS_FILE, proposals_table(proposals))
    if with_graph:
        from tagmap.posegraph import build_pose_graph

        nodes, edges, _ = build_pose_graph(vt, mesh, radius_m=2.5)
        artifacts.write_pose_graph(d, nodes, edges)
    if with_images:
        from PIL import Image

        (d / "images").mkdir(exist_ok=True)
        for i in range(N_VIEWS):
            if i == missing_image:
                continue
            rgb = np.zeros((120, 160, 3), np.uint8)
            rgb[..., 1] = 20 * i
            rgb[:, : 8 * (i + 1), 2] = 200
            Image.fromarray(rgb).save(d / "images" / f"v{i}.png")
    return d


def rotation_about(axis, angle_deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a /= np.linalg.norm(a)
    t = np.radians(angle_deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def tagmap_cli(*args: str, timeout: float = 300):
    """Run the installed `tagmap` console script (as a user would) and return the completed process."""
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("tagmap")
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout)
