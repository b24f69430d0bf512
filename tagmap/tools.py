"""The paper's tool API (section 3.3): what an LLM calls to ground language in a tag map.

``localize_tag(tag)`` returns a tag's region proposals (ids ``tag#k``, votes, boxes);
``region_region_dist(r1, r2)`` and ``point_region_dist(p, r)`` measure between regions (proposal
ids) and points (x, y, z in metres): over the scene's pose graph when the map has one, else the
Euclidean distance between boxes (0 when they overlap); every answer says which method it used.
``list_tags()`` lists the vocabulary of the map. Every result is a JSON-serialisable dict; errors an
LLM can recover from are results too (``found: false`` with a message), never exceptions.

``tool_schemas()`` gives OpenAI Chat Completions function-tool definitions and ``call(name, args)``
dispatches a tool call (``args`` as the JSON string the API delivers, or a dict), so an LLM client
plugs in without glue.
"""

from __future__ import annotations

import difflib
import json
import math
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from tagmap import artifacts
from tagmap.localize import LocalizationParams, localize_tag as _localize_tag
from tagmap.posegraph import PoseGraph
from tagmap.tag_map import TagMap

N_NEAREST_TAGS = 5


def _f(x: float) -> float:
    return float(round(float(x), 6))


def _box_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance between two boxes (lo, hi) or points; 0 when they overlap."""
    gap = np.maximum(0.0, np.maximum(b[0] - a[1], a[0] - b[1]))
    return float(np.linalg.norm(gap))


class TagMapTools:
    """Tool calls over one tag map, its proposals and (optionally) its pose graph."""

    def __init__(
        self, tag_map: TagMap, proposals: pa.Table | None = None, pose_graph: PoseGraph | None = None,
        params: LocalizationParams | None = None,
    ) -> None:
        """``proposals`` None: each tag is localized on first use with ``params`` (default ones)."""
        self.tag_map = tag_map
        self.params = params or LocalizationParams()
        self.pose_graph = pose_graph
        self._by_tag: dict[str, list[dict]] = {}
        self._precomputed = proposals is not None
        if proposals is not None:
            for row in artifacts.conform(proposals, "proposals").to_pylist():
                self._by_tag.setdefault(row["tag"], []).append(row)
            for rows in self._by_tag.values():
                rows.sort(key=lambda r: int(r["proposal_id"].rsplit("#", 1)[1]))

    @classmethod
    def open(cls, map_dir: str | os.PathLike, params: LocalizationParams | None = None) -> "TagMapTools":
        """Load a map directory: the tag map, ``proposals.parquet`` when present (else proposals
        are computed lazily, with ``params`` or the manifest's localization parameters), and the
        pose graph (with ``mesh.ply``) when present."""
        d = Path(map_dir)
        tm = artifacts.load_map(d)
        proposals_path = d / artifacts.PROPOSALS_FILE
        proposals = artifacts.read_proposals(proposals_path) if proposals_path.exists() else None
        if params is None:
            params = _params_from_manifest(artifacts.read_manifest(d / artifacts.MANIFEST_FILE))
        return cls(tm, proposals, PoseGraph.load(d), params)

    # --- helpers ---------------------------------------------------------------------------------------
    def _proposals_of(self, tag: str) -> list[dict]:
        if tag not in self._by_tag:
            self._by_tag[tag] = [] if self._precomputed else _localize_tag(self.tag_map, tag, self.params).to_pylist()
        return self._by_tag[tag]

    def _resolve_tag(self, tag: str) -> str | None:
        if tag in self.tag_map:
            return tag
        norm = " ".join(str(tag).strip().lower().replace("_", " ").split())
        for t in self.tag_map.unique_tags():
            if " ".join(t.lower().replace("_", " ").split()) == norm:
                return t
        return None

    def _not_in_map(self, tag: str) -> dict:
        tags = list(self.tag_map.tag_counts().keys()) or self.tag_map.unique_tags()
        nearest = difflib.get_close_matches(str(tag).lower(), tags, n=N_NEAREST_TAGS, cutoff=0.0)
        return {"found": False, "tag": tag, "message": f"{tag!r} is not in the map", "nearest_tags": nearest}

    def _region(self, region_id: str) -> tuple[np.ndarray | None, dict | None]:
        """((lo, hi) box, None) for a proposal id, or (None, error result)."""
        rid = str(region_id)
        tag, sep, k = rid.rpartition("#")
        resolved = self._resolve_tag(tag) if sep else None
        if resolved is None:
            msg = (f"{rid!r} is not a region of the map; regions are proposal ids from localize_tag, "
                   "such as 'fridge#0'")
            out = {"found": False, "region": rid, "message": msg}
            if sep and tag:
                out["nearest_tags"] = self._not_in_map(tag)["nearest_tags"]
            return None, out
        rows = self._proposals_of(resolved)
        for r in rows:
            if r["proposal_id"] == f"{resolved}#{k}":
                return np.array([[r["xmin"], r["ymin"], r["zmin"]], [r["xmax"], r["ymax"], r["zmax"]]]), None
        ids = [r["proposal_id"] for r in rows]
        return None, {"found": False, "region": rid,
                      "message": f"{rid!r} is not a region of the map; {resolved!r} has regions {ids}"}

    @staticmethod
    def _point(p: Any) -> tuple[np.ndarray | None, dict | None]:
        try:
            if isinstance(p, dict):
                p = [p["x"], p["y"], p["z"]]
            if isinstance(p, str):
                p = [float(v) for v in p.replace(",", " ").split()]
            a = np.asarray(p, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, KeyError):
            a = np.zeros(0)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            return None, {"found": False, "message": f"point {p!r} is not three finite numbers [x, y, z] in metres"}
        return a, None

    def _distance(self, a: np.ndarray, b: np.ndarray, what: dict) -> dict:
        """a, b: (2, 3) boxes (a point has lo == hi)."""
        euclid = _box_distance(a, b)
        out = {"found": True, **what}
        if self.pose_graph is not None and self.pose_graph.n_nodes:
            place = lambda x: x[0] if np.array_equal(x[0], x[1]) else np.r_[x[0], x[1]]  # noqa: E731
            path = self.pose_graph.path(place(a), place(b))
            out.update(method="pose_graph", euclidean_m=_f(euclid))
            if path.reachable:
                out.update(distance_m=_f(path.length_m), reachable=True,
                           path={k: v for k, v in path.to_dict().items() if k != "reason"})
            else:
                out.update(distance_m=None, reachable=False, message=path.reason)
            return out
        out.update(method="euclidean", distance_m=_f(euclid), reachable=True)
        return out

    # --- the tools -----------------------------------------------------------------------------------------
    def localize_tag(self, tag: str) -> dict:
        """Region proposals of a tag, most votes first; unknown tags list the nearest tags."""
        resolved = self._resolve_tag(tag)
        if resolved is None:
            return self._not_in_map(tag)
        props = []
        for r in self._proposals_of(resolved):
            lo = [r["xmin"], r["ymin"], r["zmin"]]
            hi = [r["xmax"], r["ymax"], r["zmax"]]
            p = {
                "id": r["proposal_id"], "votes": int(r["votes"]), "level": _f(r["level"]),
                "box": {"min": [_f(v) for v in lo], "max": [_f(v) for v in hi]},
                "center": [_f((a + b) / 2) for a, b in zip(lo, hi)],
                "size": [_f(b - a) for a, b in zip(lo, hi)],
                "n_voxels": int(r["n_voxels"]),
            }
            if r.get("score") is not None and not (isinstance(r["score"], float) and math.isnan(r["score"])):
                p["score"] = _f(r["score"])
            props.append(p)
        out = {"found": True, "tag": resolved, "n_viewpoints": len(self.tag_map.observations(resolved).rows),
               "units": "m", "proposals": props}
        if resolved != tag:
            out["matched"] = f"{tag!r} matched the map's tag {resolved!r}"
        if not props:
            out["message"] = f"{resolved!r} is in the map but no region was found (too few viewpoints agree)"
        return out

    def region_region_dist(self, r1: str, r2: str) -> dict:
        """Distance between two regions (proposal ids) in metres."""
        a, err = self._region(r1)
        if err:
            return err
        b, err = self._region(r2)
        if err:
            return err
        return self._distance(a, b, {"region_1": r1, "region_2": r2})

    def point_region_dist(self, p: Any, r: str) -> dict:
        """Distance from a point [x, y, z] (metres) to a region (proposal id)."""
        pt, err = self._point(p)
        if err:
            return err
        b, err = self._region(r)
        if err:
            return err
        return self._distance(np.stack([pt, pt]), b, {"point": [_f(v) for v in pt], "region": r})

    def list_tags(self) -> dict:
        """Every tag of the map with the number of (kept) viewpoints that saw it."""
        counts = self.tag_map.tag_counts()
        return {"n_tags": len(counts), "tags": [{"tag": t, "n_viewpoints": n} for t, n in counts.items()]}

    # --- LLM plumbing --------------------------------------------------------------------------------------
    @staticmethod
    def tool_schemas(include_list_tags: bool = False) -> list[dict]:
        """OpenAI Chat Completions ``tools`` entries (see the module function)."""
        return tool_schemas(include_list_tags)

    def _dispatch(self) -> dict[str, Callable[..., dict]]:
        return {
            "localize_tag": self.localize_tag, "region_region_dist": self.region_region_dist,
            "point_region_dist": self.point_region_dist, "list_tags": self.list_tags,
        }

    def call(self, name: str, arguments: str | dict | None = None) -> dict:
        """Run one tool call; ``arguments`` is the JSON string from the API, a dict, or None."""
        tools = self._dispatch()
        if name not in tools:
            return {"error": f"unknown tool {name!r}; available: {sorted(tools)}"}
        if arguments is None or arguments == "":
            args: Any = {}
        elif isinstance(arguments, str):
            try:
                args = json.loads(arguments)
            except json.JSONDecodeError as exc:
                return {"error": f"arguments of {name} are not valid JSON: {exc}"}
        else:
            args = arguments
        if not isinstance(args, dict):
            return {"error": f"arguments of {name} must be a JSON object"}
        schema = next((s["function"]["parameters"] for s in tool_schemas(include_list_tags=True)
                       if s["function"]["name"] == name))
        missing = [k for k in schema.get("required", []) if k not in args]
        extra = [k for k in args if k not in schema["properties"]]
        if missing or extra:
            return {"error": f"{name} takes {sorted(schema['properties'])}; missing {missing}, unexpected {extra}"}
        return tools[name](**args)

    def call_json(self, name: str, arguments: str | dict | None = None) -> str:
        """``call`` serialised, the content of a ``tool`` message."""
        return json.dumps(self.call(name, arguments))


def _params_from_manifest(manifest: dict | None) -> LocalizationParams:
    params = (manifest or {}).get("parameters", {}) if isinstance(manifest, dict) else {}
    for key in ("proposals", "localize", "localization"):  # the pipeline's stage name first
        if isinstance(params.get(key), dict):
            try:
                return LocalizationParams.from_dict(params[key])
            except (TypeError, ValueError):
                break
    return LocalizationParams()


def tool_schemas(include_list_tags: bool = False) -> list[dict]:
    """OpenAI Chat Completions ``tools`` entries for the paper's three tools (plus list_tags)."""
    region = {"type": "string", "description": "A region id returned by localize_tag, such as 'fridge#0'."}
    tools = [
        {"type": "function", "function": {
            "name": "localize_tag",
            "description": ("Find where a tag (an object or place name from the map's vocabulary) is in the "
                            "scene. Returns region proposals with ids, votes (how many viewpoints agree; more "
                            "is more confident) and axis-aligned boxes in metres. An unknown tag returns "
                            "found=false and the nearest tags of the map."),
            "parameters": {"type": "object", "properties": {
                "tag": {"type": "string", "description": "The tag to localize, such as 'fridge'."}},
                "required": ["tag"], "additionalProperties": False}}},
        {"type": "function", "function": {
            "name": "region_region_dist",
            "description": ("Distance in metres between two regions: the walking path length over the "
                            "scene's pose graph when the map has one, else the straight-line distance between "
                            "their boxes (0 when they overlap). The result names the method used."),
            "parameters": {"type": "object", "properties": {"r1": region, "r2": region},
                           "required": ["r1", "r2"], "additionalProperties": False}}},
        {"type": "function", "function": {
            "name": "point_region_dist",
            "description": ("Distance in metres from a point to a region: the walking path length over the "
                            "pose graph when the map has one, else the straight-line distance to the box."),
            "parameters": {"type": "object", "properties": {
                "p": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                      "description": "The point [x, y, z] in metres, world frame."},
                "r": region}, "required": ["p", "r"], "additionalProperties": False}}},
    ]
    if include_list_tags:
        tools.append({"type": "function", "function": {
            "name": "list_tags",
            "description": "List every tag of the map with the number of viewpoints that saw it.",
            "parameters": {"type": "object", "properties": {}, "required": [], "additionalProperties": False}}})
    return tools
