"""GLB (glTF binary) export of a map: one node per proposal box, frusta, pose graph, path and mesh
(``tagmap export --format glb``; docs/viewer.md)."""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

import tagmap
from tagmap.mapdir.atomic import atomic_path
from tagmap.viz.content import FRUSTUM_RGB, GRAPH_RGB, MESH_RGB, PATH_RGB, ExportContent
from tagmap.viz.scene import BOX_EDGES, FRUSTUM_EDGES, box_corners, up_basis


# --- GLB -------------------------------------------------------------------------------------------------------
class _Gltf:
    def __init__(self) -> None:
        self.buffer = bytearray()
        self.doc: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": f"tagmap {tagmap.__version__}"},
            "buffers": [],
            "bufferViews": [],
            "accessors": [],
            "meshes": [],
            "nodes": [],
            "materials": [
                {
                    "name": "lines",
                    "pbrMetallicRoughness": {
                        "baseColorFactor": [1, 1, 1, 1],
                        "metallicFactor": 0.0,
                        "roughnessFactor": 1.0,
                    },
                },
                {
                    "name": "mesh",
                    "doubleSided": True,
                    "pbrMetallicRoughness": {
                        "baseColorFactor": [1, 1, 1, 1],
                        "metallicFactor": 0.0,
                        "roughnessFactor": 1.0,
                    },
                },
            ],
        }

    def _view(self, data: bytes, target: int) -> int:
        while len(self.buffer) % 4:
            self.buffer.append(0)
        self.doc["bufferViews"].append(
            {"buffer": 0, "byteOffset": len(self.buffer), "byteLength": len(data), "target": target}
        )
        self.buffer.extend(data)
        return len(self.doc["bufferViews"]) - 1

    def _accessor(
        self, a: np.ndarray, component: int, kind: str, target: int, normalized: bool = False, bounds: bool = False
    ) -> int:
        acc = {
            "bufferView": self._view(a.tobytes(), target),
            "componentType": component,
            "count": int(a.shape[0]) if kind != "SCALAR" else int(a.size),
            "type": kind,
        }
        if normalized:
            acc["normalized"] = True
        if bounds:
            acc["min"] = [float(v) for v in a.min(axis=0)]
            acc["max"] = [float(v) for v in a.max(axis=0)]
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def primitive_node(
        self,
        name: str,
        positions: np.ndarray,
        colors: np.ndarray,
        indices: np.ndarray,
        mode: int,
        material: int,
        extras: dict | None = None,
    ) -> int:
        pos = np.ascontiguousarray(positions, dtype="<f4").reshape(-1, 3)
        rgba = np.ascontiguousarray(np.column_stack([colors, np.full(len(colors), 255)]), dtype=np.uint8)
        idx = np.ascontiguousarray(indices, dtype="<u4").reshape(-1)
        prim = {
            "attributes": {
                "POSITION": self._accessor(pos, 5126, "VEC3", 34962, bounds=True),
                "COLOR_0": self._accessor(rgba, 5121, "VEC4", 34962, normalized=True),
            },
            "indices": self._accessor(idx, 5125, "SCALAR", 34963),
            "mode": mode,
            "material": material,
        }
        self.doc["meshes"].append({"name": name, "primitives": [prim]})
        node = {"name": name, "mesh": len(self.doc["meshes"]) - 1}
        if extras:
            node["extras"] = extras
        self.doc["nodes"].append(node)
        return len(self.doc["nodes"]) - 1

    def finish(self, root_name: str, children: list[int], matrix: np.ndarray, extras: dict) -> bytes:
        self.doc["nodes"].append(
            {
                "name": root_name,
                "children": children,
                "matrix": [float(v) for v in np.asarray(matrix).T.reshape(-1)],
                "extras": extras,
            }
        )
        root = len(self.doc["nodes"]) - 1
        self.doc["scenes"] = [{"name": "tagmap", "nodes": [root]}]
        self.doc["scene"] = 0
        while len(self.buffer) % 4:
            self.buffer.append(0)
        self.doc["buffers"] = [{"byteLength": len(self.buffer)}]
        js = json.dumps(self.doc, separators=(",", ":")).encode("utf-8")
        js += b" " * (-len(js) % 4)
        total = 12 + 8 + len(js) + 8 + len(self.buffer)
        return (
            struct.pack("<III", 0x46546C67, 2, total)
            + struct.pack("<II", len(js), 0x4E4F534A)
            + js
            + struct.pack("<II", len(self.buffer), 0x004E4942)
            + bytes(self.buffer)
        )


def y_up_matrix(up: Sequence[float]) -> np.ndarray:
    """4x4 rotation taking the world's up to glTF's +Y (for up = +z: (x, y, z) -> (x, z, -y))."""
    e1, e2, u = up_basis(up)
    M = np.eye(4)
    M[:3, :3] = np.stack([e1, u, -e2])
    return M


def write_glb(path: str | os.PathLike, c: ExportContent, source: str = "") -> dict:
    g = _Gltf()
    children = []
    for p, rgb in c.boxes:
        corners = box_corners(p.box)
        children.append(
            g.primitive_node(
                p.proposal_id,
                corners,
                np.tile(rgb, (8, 1)),
                BOX_EDGES,
                1,
                0,
                {"tag": p.tag, "proposal_id": p.proposal_id, "votes": int(p.votes), "box": [float(v) for v in p.box]},
            )
        )
    if len(c.frusta):
        k = len(c.frusta)
        idx = (FRUSTUM_EDGES[None, :, :] + 5 * np.arange(k)[:, None, None]).reshape(-1, 2)
        children.append(
            g.primitive_node(
                "frusta",
                c.frusta.reshape(-1, 3),
                np.tile(FRUSTUM_RGB, (5 * k, 1)),
                idx,
                1,
                0,
                {"viewpoint_ids": c.frustum_ids},
            )
        )
    if c.graph is not None and len(c.graph[1]):
        pos, edges = c.graph
        children.append(g.primitive_node("pose_graph", pos, np.tile(GRAPH_RGB, (len(pos), 1)), edges, 1, 0))
    if c.path is not None and len(c.path) >= 2:
        n = len(c.path)
        children.append(
            g.primitive_node(
                "path",
                c.path,
                np.tile(PATH_RGB, (n, 1)),
                np.column_stack([np.arange(n - 1), np.arange(1, n)]),
                1,
                0,
                {"goal": c.goal} if c.goal else None,
            )
        )
    if c.mesh is not None:
        col = (
            np.tile(MESH_RGB, (len(c.mesh.vertices), 1))
            if c.mesh.colors is None
            else np.clip(np.round(c.mesh.colors * 255), 0, 255)
        )
        children.append(g.primitive_node("mesh", c.mesh.vertices, col, c.mesh.triangles, 4, 1))
    data = g.finish(
        "world",
        children,
        y_up_matrix(c.up),
        {
            "source": source,
            "units": "m",
            "up": [float(v) for v in c.up],
            "note": "vertices are in the map's world frame; this node turns its up onto glTF +Y",
        },
    )
    with atomic_path(path, suffix=".glb") as tmp:
        tmp.write_bytes(data)
    return {"nodes": len(children) + 1, "boxes": len(c.boxes), "bytes": len(data)}
