"""``tagmap export``: a map's geometry for other tools, as PLY, glTF binary (GLB) or a Rerun recording.

What goes in (``ExportContent``): the proposals of every tag (or of ``tags``) as boxes coloured by
votes (the viewer's colours: within each tag, pale yellow for the fewest votes to red for the
most), the frusta of the kept viewpoints that saw those tags (all kept viewpoints when no tag is
named), the pose graph, optionally a path and goal from ``tagmap ask --json``, and the mesh
(unless left out; optionally decimated). World frame, metres.

- PLY (binary little-endian): ``vertex`` (x, y, z, red, green, blue), ``face`` (the mesh), ``edge``
  (vertex1, vertex2: the two properties trimesh, MeshLab and Blender read as line segments) and
  ``edge_info`` (red, green, blue, ``box_index``, ``kind``: row i describes edge i; readers that do
  not know the element skip it). ``box_index`` is the box an edge belongs to (-1 for other
  edges); header comments ``box I: ID (tag T, votes V)`` map each index to its proposal id, and
  ``kind`` is 0 box, 1 frustum, 2 pose graph, 3 path. (Until issue 22 the edge element held these
  properties itself, which trimesh refused: "edges are not (n, 2)".)
- GLB: one node per box, named by its proposal id (12 line segments, vertex colours, ``extras``
  with tag, votes and box), nodes ``frusta``, ``pose_graph``, ``path`` and ``mesh``, all children
  of a root node ``world`` whose matrix turns the world's up onto glTF's +Y (the vertices stay in
  the map's world frame).
- RRD (``rerun-sdk``, the optional extra ``tagmap[rerun]``): the mesh, boxes under
  ``world/proposals/<tag>`` labelled with their ids, each kept camera under
  ``world/cameras/<viewpoint>`` (pose, pinhole, a thumbnail of its image when the image file is
  found), the pose graph and the path.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import tagmap
from tagmap.errors import InputError, TagmapError
from tagmap.mapdir.atomic import atomic_path
from tagmap.viz.content import (  # noqa: F401  (gather, ExportContent: this module's API before issue 19)
    FRUSTUM_RGB,
    GRAPH_RGB,
    KIND_BOX,
    KIND_FRUSTUM,
    KIND_GRAPH,
    KIND_PATH,
    MESH_RGB,
    PATH_RGB,
    ExportContent,
    gather,
)
from tagmap.viz.scene import BOX_EDGES, FRUSTUM_DEPTH_M, FRUSTUM_EDGES, AskResult, MapScene, box_corners

FORMATS = ("ply", "glb", "rrd")
RERUN_EXTRA_MESSAGE = (
    "--format rrd needs the optional extra tagmap[rerun] (rerun-sdk): "
    "pip install 'tagmap[rerun]' (make setup installs it)"
)
THUMBNAIL_WIDTH = 160


# --- PLY -------------------------------------------------------------------------------------------------------
def _comment(text: str) -> str:
    """One header line: PLY headers are ASCII, so other characters are escaped (\\xe9, \\u00e9)."""
    line = " ".join(str(text).split())
    return "comment " + line.encode("ascii", "backslashreplace").decode("ascii")


def write_ply(path: str | os.PathLike, c: ExportContent, source: str = "") -> dict:
    verts: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    edges: list[np.ndarray] = []
    ecols: list[np.ndarray] = []
    box_index: list[np.ndarray] = []
    kinds: list[np.ndarray] = []
    offset = 0

    def add(points: np.ndarray, rgb, pairs: np.ndarray, kind: int, box: int = -1, vrgb: np.ndarray | None = None):
        nonlocal offset
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        verts.append(points)
        cols.append(np.tile(np.asarray(rgb, np.uint8), (len(points), 1)) if vrgb is None else vrgb)
        if len(pairs):
            edges.append(np.asarray(pairs, dtype=np.int64).reshape(-1, 2) + offset)
            ecols.append(np.tile(np.asarray(rgb, np.uint8), (len(pairs), 1)))
            box_index.append(np.full(len(pairs), box, dtype=np.int32))
            kinds.append(np.full(len(pairs), kind, dtype=np.uint8))
        offset += len(points)

    n_mesh_v = 0
    if c.mesh is not None:
        mc = None if c.mesh.colors is None else np.clip(np.round(c.mesh.colors * 255), 0, 255).astype(np.uint8)
        add(c.mesh.vertices, MESH_RGB, np.zeros((0, 2)), -1, vrgb=mc)
        n_mesh_v = len(c.mesh.vertices)
    for i, (p, rgb) in enumerate(c.boxes):
        add(box_corners(p.box), rgb, BOX_EDGES, KIND_BOX, box=i)
    for f in c.frusta:
        add(f, FRUSTUM_RGB, FRUSTUM_EDGES, KIND_FRUSTUM)
    if c.graph is not None and len(c.graph[0]):
        add(c.graph[0], GRAPH_RGB, c.graph[1], KIND_GRAPH)
    if c.path is not None and len(c.path) >= 1:
        n = len(c.path)
        add(c.path, PATH_RGB, np.column_stack([np.arange(n - 1), np.arange(1, n)]), KIND_PATH)

    V = np.concatenate(verts) if verts else np.zeros((0, 3))
    VC = np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)
    E = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    edt = np.dtype([("vertex1", "<i4"), ("vertex2", "<i4")])
    idt = np.dtype([("red", "u1"), ("green", "u1"), ("blue", "u1"), ("box_index", "<i4"), ("kind", "u1")])
    va = np.empty(len(V), vdt)
    va["x"], va["y"], va["z"] = V[:, 0], V[:, 1], V[:, 2]
    va["red"], va["green"], va["blue"] = VC[:, 0], VC[:, 1], VC[:, 2]
    ea = np.empty(len(E), edt)
    ia = np.empty(len(E), idt)
    if len(E):
        EC = np.concatenate(ecols)
        ea["vertex1"], ea["vertex2"] = E[:, 0], E[:, 1]
        ia["red"], ia["green"], ia["blue"] = EC[:, 0], EC[:, 1], EC[:, 2]
        ia["box_index"] = np.concatenate(box_index)
        ia["kind"] = np.concatenate(kinds)
    faces = c.mesh.triangles if c.mesh is not None else np.zeros((0, 3), np.int64)
    fa = np.empty(len(faces), np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    fa["n"] = 3
    fa["v"] = faces
    head = [
        "ply",
        "format binary_little_endian 1.0",
        _comment(f"tagmap {tagmap.__version__} export of {source}"),
        _comment("world frame, metres; up " + ", ".join(f"{v:.4f}" for v in c.up)),
        _comment("edge_info row i: colour, box_index and kind of edge i"),
        _comment("edge kind: 0 box, 1 frustum, 2 pose graph, 3 path; box_index -1 = not a box"),
        _comment(f"mesh: the first {n_mesh_v} vertices and every face"),
    ]
    head += [_comment(f"box {i}: {p.proposal_id} (tag {p.tag}, votes {p.votes})") for i, (p, _) in enumerate(c.boxes)]
    head += [
        f"element vertex {len(va)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        f"element face {len(fa)}",
        "property list uchar int vertex_indices",
        f"element edge {len(ea)}",
        "property int vertex1",
        "property int vertex2",
        f"element edge_info {len(ia)}",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property int box_index",
        "property uchar kind",
        "end_header",
    ]
    with atomic_path(path, suffix=".ply") as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("utf-8"))
        fh.write(va.tobytes())
        fh.write(fa.tobytes())
        fh.write(ea.tobytes())
        fh.write(ia.tobytes())
    return {"vertices": int(len(va)), "edges": int(len(ea)), "faces": int(len(fa)), "boxes": len(c.boxes)}


# --- RRD -------------------------------------------------------------------------------------------------------
def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise TagmapError(RERUN_EXTRA_MESSAGE) from None
    return rr


def resolve_image(scene: MapScene, image_path: str) -> Path | None:
    """The image file of a viewpoint: absolute, else under the scene folder the manifest names, else
    under the map directory; None when not found."""
    if not image_path:
        return None
    p = Path(image_path)
    candidates = [p] if p.is_absolute() else []
    section = scene.manifest.get("scene") if isinstance(scene.manifest, dict) else None
    scene_dir = section.get("scene_dir") if isinstance(section, dict) else None  # a manifest may hold anything
    if not p.is_absolute():
        if isinstance(scene_dir, str) and scene_dir:
            candidates.append(Path(scene_dir) / p)
        candidates.append(scene.map_dir / p)
    return next((c for c in candidates if c.is_file()), None)


def thumbnail_jpeg(path: Path, width: int = THUMBNAIL_WIDTH) -> tuple[bytes, int, int] | None:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as opened:
            im = opened.convert("RGB")
            h = max(1, round(im.height * width / im.width))
            im = im.resize((width, h))
            import io

            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=80)
            return buf.getvalue(), width, h
    except (OSError, UnidentifiedImageError, ValueError):
        return None


def _entity_part(name: str) -> str:
    rr = _rerun()
    return rr.escape_entity_path_part(str(name))


def write_rrd(
    path: str | os.PathLike,
    c: ExportContent,
    scene: MapScene,
    thumbnails: bool = True,
    frustum_depth_m: float = FRUSTUM_DEPTH_M,
) -> dict:
    rr = _rerun()
    info = {"boxes": len(c.boxes), "cameras": 0, "thumbnails": 0, "missing_images": 0}
    with atomic_path(path, suffix=".rrd") as tmp:
        rec = rr.RecordingStream("tagmap", recording_id=f"tagmap-{scene.name}")
        rec.save(str(tmp))
        up = np.asarray(c.up)
        axes = {
            (0, 0, 1): rr.ViewCoordinates.RIGHT_HAND_Z_UP,
            (0, 1, 0): rr.ViewCoordinates.RIGHT_HAND_Y_UP,
            (1, 0, 0): rr.ViewCoordinates.RIGHT_HAND_X_UP,
        }
        key = tuple(int(round(v)) for v in up) if np.allclose(np.abs(up), np.round(np.abs(up)), atol=1e-6) else None
        if key in axes:
            rec.log("world", axes[key], static=True)
        if c.mesh is not None:
            kw = {}
            if c.mesh.colors is not None:
                kw["vertex_colors"] = np.clip(np.round(c.mesh.colors * 255), 0, 255).astype(np.uint8)
            rec.log(
                "world/mesh",
                rr.Mesh3D(
                    vertex_positions=c.mesh.vertices.astype(np.float32),
                    triangle_indices=c.mesh.triangles.astype(np.uint32),
                    **kw,
                ),
                static=True,
            )
        by_tag: dict[str, list] = {}
        for p, rgb in c.boxes:
            by_tag.setdefault(p.tag, []).append((p, rgb))
        for tag, items in by_tag.items():
            b = np.array([p.box for p, _ in items], dtype=np.float64)
            rec.log(
                f"world/proposals/{_entity_part(tag)}",
                rr.Boxes3D(
                    centers=(b[:, :3] + b[:, 3:]) / 2,
                    half_sizes=(b[:, 3:] - b[:, :3]) / 2,
                    labels=[p.proposal_id for p, _ in items],
                    colors=[rgb for _, rgb in items],
                    show_labels=True,
                ),
                rr.AnyValues(votes=[int(p.votes) for p, _ in items], tag=[tag] * len(items)),
                static=True,
            )
        vt = scene.viewpoints
        for row, vid in zip(c.frustum_rows, c.frustum_ids):
            ent = f"world/cameras/{_entity_part(vid)}"
            T = vt.T_world_cam[row]
            rec.log(ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
            w, h = int(vt.width[row]), int(vt.height[row])
            K = np.array([[vt.fx[row], 0, vt.cx[row]], [0, vt.fy[row], vt.cy[row]], [0, 0, 1]], dtype=np.float64)
            thumb = None
            if thumbnails:
                img = resolve_image(scene, str(vt.image_path[row]))
                thumb = thumbnail_jpeg(img) if img is not None else None
                if thumb is None:
                    info["missing_images"] += 1
            if thumb is not None:
                data, tw, th = thumb
                S = np.diag([tw / w, th / h, 1.0])
                K, w, h = S @ K, tw, th
            rec.log(
                ent,
                rr.Pinhole(
                    image_from_camera=K,
                    resolution=[w, h],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=frustum_depth_m,
                ),
                static=True,
            )
            if thumb is not None:
                rec.log(f"{ent}/image", rr.EncodedImage(contents=thumb[0], media_type="image/jpeg"), static=True)
                info["thumbnails"] += 1
            info["cameras"] += 1
        if c.graph is not None and len(c.graph[0]):
            pos, edges = c.graph
            rec.log("world/pose_graph/nodes", rr.Points3D(pos, radii=0.02, colors=[GRAPH_RGB]), static=True)
            if len(edges):
                rec.log(
                    "world/pose_graph/edges", rr.LineStrips3D(pos[edges], colors=[GRAPH_RGB], radii=0.005), static=True
                )
        if c.path is not None and len(c.path) >= 2:
            rec.log("world/path", rr.LineStrips3D([c.path], colors=[PATH_RGB], radii=0.02), static=True)
        if c.goal and c.goal.get("point") is not None:
            rec.log(
                "world/goal",
                rr.Points3D(
                    [c.goal["point"]], colors=[PATH_RGB], radii=0.08, labels=[str(c.goal.get("proposal_id") or "goal")]
                ),
                static=True,
            )
        counts = scene.tag_counts()
        rec.log(
            "tags",
            rr.TextDocument(
                "\n".join(f"- {t}: {n} viewpoints" for t, n in counts.items()), media_type=rr.MediaType.MARKDOWN
            ),
            static=True,
        )
        rec.flush()
        rec.disconnect()
    return info


def export(
    scene: MapScene,
    fmt: str,
    path: str | os.PathLike,
    tags: Sequence[str] = (),
    ask: AskResult | None = None,
    with_mesh: bool = True,
    max_triangles: int | None = None,
    frustum_depth_m: float = FRUSTUM_DEPTH_M,
    thumbnails: bool = True,
    progress: bool = False,
) -> dict:
    """Write ``path`` in ``fmt`` (ply, glb, rrd); returns counts of what went in."""
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if fmt == "rrd":
        _rerun()  # fail before any work when the extra is missing
    c = gather(scene, tags, ask, with_mesh, max_triangles, frustum_depth_m, progress=progress)
    source = str(scene.map_dir.resolve())
    if fmt == "ply":
        info = write_ply(path, c, source)
    elif fmt == "glb":
        from tagmap.viz.gltf import write_glb

        info = write_glb(path, c, source)
    else:
        info = write_rrd(path, c, scene, thumbnails, frustum_depth_m)
    info.update(
        frusta=int(len(c.frusta)),
        mesh_triangles=0 if c.mesh is None else c.mesh.n_triangles,
        notes=c.notes,
        path=str(path),
        format=fmt,
    )
    return info
