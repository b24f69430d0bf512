"""Ground truth for the evaluation: labelled boxes, the geometry for the grid graph, and which
tags count for each class.

Three sources (``load_ground_truth`` picks by what the path is):

1. **mmdet3d instance data** (ScanNet): the prefix of ``PREFIX_vert_all.npy`` (``scannet.py``).
   The 27-ish GT boxes with their detection-class names are the object labels; the geometry is
   the splat surface of the labelled vertices. Tags per class: the class name plus the tags of its
   nyu40 id in ``data/class_tags/scannet_nyu40.tsv``. No regions (ScanNet has no room labels).
2. **A scene folder** (procedural apartments, ``tagmap simulate-views`` output): its
   ``instances.json`` gives object and region labels (the class is the tag a perfect tagger
   gives, so each class maps to itself), ``mesh.ply`` the geometry (sampled densely); the rooms'
   boxes bound the grid graph. A simulated ScanNet folder carries ``gt_source`` in
   ``scene.json``, pointing back at its mmdet3d prefix, which is then used instead.
3. **A plain box file** (JSON, documented in docs/evaluation.md)::

       {"format": "tagmap-gt-boxes", "version": 1,
        "mesh": "mesh.ply",                       # relative to the file; normals face free space
        "instances": [{"class": "bed", "kind": "object", "box": [xmin, ymin, zmin, xmax, ymax, zmax]}],
        "class_tags": {"bed": ["bed", "mattress"]},   # optional; default: the class itself
        "class_table": "matterport_objects"}         # optional: data/class_tags/<name>.tsv

   ``within`` (optional): a list of boxes that bound the grid graph.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.evaluation.grid_graph import SceneGeometry
from tagmap.resources import data_dir
from tagmap.scenes.scene_folder import as_box

CLASS_TAGS_DIR = data_dir() / "class_tags"
BOX_FILE_FORMAT = "tagmap-gt-boxes"


@dataclass(frozen=True)
class LabelledInstance:
    id: int
    class_name: str
    kind: str  # "object" | "region"
    box: tuple[float, float, float, float, float, float]


@dataclass
class GroundTruth:
    """Labels of one scene, the tags that count for each class, and (lazily) its geometry."""

    name: str
    instances: list[LabelledInstance]
    class_tags: dict[str, set[str]]
    geometry_loader: Callable[[], SceneGeometry] = field(repr=False)
    within_boxes: np.ndarray | None = None
    source: str = ""

    @cached_property
    def geometry(self) -> SceneGeometry:
        return self.geometry_loader()

    def of_kind(self, kind: str) -> list[LabelledInstance]:
        k = {"objects": "object", "regions": "region"}.get(kind, kind)
        return [i for i in self.instances if i.kind == k]

    def classes(self, kind: str) -> list[str]:
        return sorted({i.class_name for i in self.of_kind(kind)})

    def tags_for(self, class_name: str) -> set[str]:
        return self.class_tags.get(class_name, {class_name}) | {class_name}


# --- class-to-tag tables ---------------------------------------------------------------------------


def read_class_table(name_or_path: str | os.PathLike) -> dict[str, set[str]]:
    """``data/class_tags/<name>.tsv`` (or a path): class -> set of tags. Comment lines start with #."""
    p = Path(name_or_path)
    if not p.suffix:
        p = CLASS_TAGS_DIR / f"{name_or_path}.tsv"
    if not p.is_file():
        raise InputError(f"{p}: no such class-to-tag table; tables live in {CLASS_TAGS_DIR}")
    lines = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    out: dict[str, set[str]] = {}
    for row in csv.DictReader(lines, delimiter="\t"):
        out.setdefault(row["class"], set()).add(row["tag"])
    return out


def read_nyu40_table() -> tuple[dict[int, str], dict[int, set[str]]]:
    """(nyu40 id -> class name, nyu40 id -> tags) from ``scannet_nyu40.tsv``."""
    p = CLASS_TAGS_DIR / "scannet_nyu40.tsv"
    lines = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    names: dict[int, str] = {}
    tags: dict[int, set[str]] = {}
    for row in csv.DictReader(lines, delimiter="\t"):
        i = int(row["nyu40id"])
        names[i] = row["class"]
        tags.setdefault(i, set()).add(row["tag"])
    return names, tags


def read_relabels(name: str = "matterport_regions") -> dict[str, str]:
    """The paper's region relabelling (``# relabel<TAB>a -> b`` lines of the table)."""
    p = CLASS_TAGS_DIR / f"{name}.tsv"
    out = {}
    for ln in p.read_text(encoding="utf-8").splitlines():
        if ln.startswith("# relabel\t"):
            src, dst = ln.split("\t", 1)[1].split(" -> ")
            out[src.strip()] = dst.strip()
    return out


# --- readers -------------------------------------------------------------------------------------


def _mesh_geometry(path: Path) -> SceneGeometry:
    import open3d as o3d

    if not path.is_file():
        raise InputError(f"{path}: missing; the evaluation needs the scene's ground-truth mesh for its grid graph")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"{path}: has no triangles; give a triangle mesh (PLY/OBJ) of the scene")
    return SceneGeometry.from_mesh(mesh)


def from_mmdet3d(path: str | os.PathLike) -> GroundTruth:
    from tagmap.evaluation.scannet import read_mmdet3d

    scene = read_mmdet3d(Path(path))
    _, nyu_tags = read_nyu40_table()
    instances: list[LabelledInstance] = []
    class_tags: dict[str, set[str]] = {}
    for i, (box, name, nyu) in enumerate(zip(scene.boxes, scene.box_names, scene.box_nyu40), start=1):
        instances.append(LabelledInstance(i, name, "object", as_box(box)))
        class_tags.setdefault(name, {name}).update(nyu_tags.get(int(nyu), set()))
    return GroundTruth(
        scene.scene_id, instances, class_tags, lambda: scene.surface.geometry, None, f"mmdet3d:{scene.prefix}"
    )


def from_scene_folder(path: str | os.PathLike) -> GroundTruth:
    from tagmap.scenes.scene_folder import INSTANCES_FILE, read_instances_json

    root = Path(path)
    params_path = root / "scene.json"
    if params_path.is_file():
        try:
            params = json.loads(params_path.read_text())
        except json.JSONDecodeError:
            params = {}
        src = params.get("gt_source") if isinstance(params, dict) else None
        if src:
            src_path = Path(src) if Path(src).is_absolute() else root / src
            return from_mmdet3d(src_path)
    instances_raw, rooms = read_instances_json(root / INSTANCES_FILE)
    instances = [LabelledInstance(i.id, i.class_name, i.kind, as_box(i.box)) for i in instances_raw]
    within = np.array([r.box for r in rooms], dtype=np.float64) if rooms else None
    if within is not None:
        within = within + np.array([-0.05, -0.05, -0.05, 0.05, 0.05, 0.05])  # nodes on the rooms' faces count
    return GroundTruth(root.name, instances, {}, lambda: _mesh_geometry(root / "mesh.ply"), within, f"scene:{root}")


def from_box_file(path: str | os.PathLike) -> GroundTruth:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a readable JSON box file ({exc}); see docs/evaluation.md") from None
    if not isinstance(doc, dict) or doc.get("format") != BOX_FILE_FORMAT:
        raise InputError(f'{p}: "format" must be "{BOX_FILE_FORMAT}" (see docs/evaluation.md)')
    if "mesh" not in doc:
        raise InputError(f'{p}: needs "mesh": the scene mesh (relative path) for the grid graph')
    instances = []
    for i, rec in enumerate(doc.get("instances", []), start=1):
        try:
            box = tuple(float(v) for v in rec["box"])
            kind = rec.get("kind", "object")
            cls = str(rec["class"])
        except (KeyError, TypeError, ValueError):
            raise InputError(f'{p}: instances[{i - 1}] needs "class" and a 6-number "box"') from None
        if len(box) != 6 or any(box[k] > box[k + 3] for k in range(3)) or kind not in ("object", "region"):
            raise InputError(
                f"{p}: instances[{i - 1}] has a bad box or kind; box = [xmin, ymin, zmin, xmax, ymax, zmax], "
                "kind = object | region"
            )
        instances.append(LabelledInstance(int(rec.get("id", i)), cls, kind, box))
    class_tags: dict[str, set[str]] = {}
    if doc.get("class_table"):
        class_tags.update(read_class_table(doc["class_table"]))
    for cls, tags in (doc.get("class_tags") or {}).items():
        class_tags.setdefault(cls, set()).update(tags)
    within = np.asarray(doc["within"], float).reshape(-1, 6) if doc.get("within") else None
    mesh_path = p.parent / doc["mesh"]
    return GroundTruth(p.stem, instances, class_tags, lambda: _mesh_geometry(mesh_path), within, f"boxes:{p}")


def load_ground_truth(path: str | os.PathLike) -> GroundTruth:
    """Pick the reader by what ``path`` is (see the module docstring)."""
    from tagmap.evaluation.scannet import is_mmdet3d

    p = Path(path)
    if p.is_dir() and (p / "instances.json").is_file():
        return from_scene_folder(p)
    if p.is_file() and p.suffix == ".json":
        return from_box_file(p)
    if is_mmdet3d(p):
        return from_mmdet3d(p)
    raise InputError(
        f"{p}: not a ground truth tagmap reads; give a scene folder with instances.json, an mmdet3d "
        "instance-data prefix (.../instance_data/scene0000_00) or a box file (docs/evaluation.md)"
    )
