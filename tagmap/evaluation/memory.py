"""Memory of a tag map against embedding maps over scene sizes (paper figure 5).

- Tag map: bytes of ``viewpoints.parquet`` + ``tags.parquet`` on disk, and in memory the Arrow
  buffer sizes of the two tables plus the tag index (``TagMap.nbytes()['tag_index']``).
- OpenScene-style: one 768-d float16 embedding per point of the scene's point cloud
  (``768 * 2`` bytes per vertex).
- OpenMask3D-style: one 768-d float16 embedding plus a one-bit-per-vertex mask per instance
  (``n_instances * (768 * 2 + ceil(n_vertices / 8))`` bytes).

The point count of a scene: a scanned mesh's vertex count (ScanNet). A procedural apartment's
mesh has a few large triangles, far fewer vertices than a scan of the same rooms, so its point
count is its surface area (occupied 5 cm voxels of dense surface samples) times the vertex density
of the ScanNet sample (vertices per occupied 5 cm voxel, measured the same way), i.e. what a scan
of it would hold. Scene size (the x axis) is the occupied volume of the mesh voxelized at 0.2 m,
as the paper measures it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tagmap.mapdir import artifacts
from tagmap.tag_map import TagMap

EMBEDDING_DIM = 768
EMBEDDING_BYTES = 2  # float16
SIZE_VOXEL_M = 0.2
DENSITY_VOXEL_M = 0.05


@dataclass
class MemoryRow:
    scene: str
    scene_volume_m3: float
    n_points: int
    n_instances: int
    n_viewpoints: int
    n_tags: int
    tag_map_disk_bytes: int
    tag_map_memory_bytes: int
    openscene_bytes: int
    openmask3d_bytes: int

    def to_dict(self) -> dict:
        return asdict(self)


def tag_map_memory_bytes(tm: TagMap) -> int:
    """Arrow buffer sizes of the viewpoint and tag tables plus the tag index."""
    vp = artifacts.viewpoints_to_arrow(tm.viewpoints)
    tags = artifacts.tags_to_arrow(tm)
    return int(vp.nbytes + tags.nbytes + tm.nbytes()["tag_index"])


def openscene_bytes(n_points: int) -> int:
    return int(n_points) * EMBEDDING_DIM * EMBEDDING_BYTES


def openmask3d_bytes(n_points: int, n_instances: int) -> int:
    return int(n_instances) * (EMBEDDING_DIM * EMBEDDING_BYTES + math.ceil(int(n_points) / 8))


def occupied_voxels(points: np.ndarray, voxel_m: float) -> int:
    return int(len(np.unique(np.floor(np.asarray(points) / voxel_m).astype(np.int64), axis=0)))


def scannet_density(vertices: np.ndarray) -> float:
    """Vertices per occupied 5 cm voxel of a scanned mesh."""
    return len(vertices) / occupied_voxels(vertices, DENSITY_VOXEL_M)


def mesh_surface_points(mesh_path: str | Path, samples_per_m2: float = 1600.0) -> np.ndarray:
    """Dense uniform samples of a mesh's surface (for voxel counts)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    n = int(max(10000, mesh.get_surface_area() * samples_per_m2))
    o3d.utility.random.seed(0)
    return np.asarray(mesh.sample_points_uniformly(number_of_points=n).points)


def memory_row(
    name: str, map_dir: str | Path, surface_points: np.ndarray, n_points: int, n_instances: int
) -> MemoryRow:
    tm = artifacts.load_map(map_dir)
    disk = artifacts.disk_bytes(map_dir)["total"]
    return MemoryRow(
        scene=name,
        scene_volume_m3=occupied_voxels(surface_points, SIZE_VOXEL_M) * SIZE_VOXEL_M**3,
        n_points=int(n_points),
        n_instances=int(n_instances),
        n_viewpoints=len(tm.viewpoints),
        n_tags=len(tm),
        tag_map_disk_bytes=int(disk),
        tag_map_memory_bytes=tag_map_memory_bytes(tm),
        openscene_bytes=openscene_bytes(n_points),
        openmask3d_bytes=openmask3d_bytes(n_points, n_instances),
    )


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def memory_markdown(rows: list[MemoryRow]) -> str:
    head = (
        "| scene | volume [m³] | points | instances | viewpoints | tags | tag map disk | tag map memory | "
        "OpenScene-style | OpenMask3D-style | OpenScene / tag map | OpenMask3D / tag map |\n|" + "---|" * 12 + "\n"
    )
    lines = []
    for r in rows:
        lines.append(
            f"| {r.scene} | {r.scene_volume_m3:.1f} | {r.n_points} | {r.n_instances} | {r.n_viewpoints} | {r.n_tags} | "
            f"{_human(r.tag_map_disk_bytes)} | {_human(r.tag_map_memory_bytes)} | {_human(r.openscene_bytes)} | "
            f"{_human(r.openmask3d_bytes)} | {r.openscene_bytes / r.tag_map_memory_bytes:.0f}x | "
            f"{r.openmask3d_bytes / r.tag_map_memory_bytes:.0f}x |"
        )
    return head + "\n".join(lines) + "\n"


def plot_memory(rows: list[MemoryRow], path: str | Path) -> Path:
    """The memory plot (``tagmap.viz.plotting``, the one plotting module): bytes over scene size."""
    from tagmap.viz.plotting import plot_memory as _plot

    return _plot(rows, path)


def compare_scenes(
    scene_dirs: Sequence[str | Path],
    out_dir: str | Path,
    density_prefix: str | Path | None = None,
    progress: bool = True,
) -> list[MemoryRow]:
    """Build (labels tagger) or reuse a map per scene folder under ``out_dir/maps``, then write
    ``memory.json``, ``memory.md`` and ``memory.png`` in ``out_dir``.

    ``density_prefix``: the mmdet3d scan whose vertex density sizes procedural point clouds
    (default: a simulated ScanNet folder among the scenes, else none: procedural scenes then count
    their dense surface samples at one point per 5 cm voxel)."""
    import json

    from tagmap.evaluation.mapping import build_evaluation_map
    from tagmap.evaluation.scannet import read_mmdet3d
    from tagmap.mapdir.atomic import write_text_atomic
    from tagmap.scenes.scene_folder import read_scene_folder

    out = Path(out_dir)
    scans = {}
    for d in scene_dirs:
        src = _gt_source(Path(d))
        if src:
            scans[str(d)] = read_mmdet3d(src)
    density = None
    if density_prefix is not None:
        density = scannet_density(read_mmdet3d(density_prefix).vertices)
    elif scans:
        density = scannet_density(next(iter(scans.values())).vertices)
    rows = []
    for d in scene_dirs:
        d = Path(d)
        map_dir = out / "maps" / d.name
        if not (map_dir / artifacts.TAGS_FILE).is_file():
            build_evaluation_map(d, map_dir, progress=progress)
        if str(d) in scans:
            scan = scans[str(d)]
            pts, n_points = scan.vertices, len(scan.vertices)
            n_inst = int(len(np.unique(scan.instance[scan.instance > 0])))
        else:
            pts = mesh_surface_points(d / "mesh.ply")
            voxels = occupied_voxels(pts, DENSITY_VOXEL_M)
            n_points = int(round(voxels * (density or 1.0)))
            n_inst = len(read_scene_folder(d, check_files=False).instances)
        rows.append(memory_row(d.name, map_dir, pts, n_points, n_inst))
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(
        out / "memory.json",
        json.dumps({"density_vertices_per_5cm_voxel": density, "rows": [r.to_dict() for r in rows]}, indent=2) + "\n",
    )
    write_text_atomic(out / "memory.md", memory_markdown(rows))
    plot_memory(rows, out / "memory.png")
    return rows


def _gt_source(scene_dir: Path) -> str | None:
    import json

    p = scene_dir / "scene.json"
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError:
        return None
    return doc.get("gt_source") if isinstance(doc, dict) else None
