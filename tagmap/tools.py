"""The paper's tool API (section 3.3): what an LLM calls to ground language in a tag map.

``localize_tag(tag)`` returns a tag's region proposals (ids ``tag#k``, votes, boxes);
``region_region_dist(r1, r2)`` and ``point_region_dist(p, r)`` measure between regions (proposal
ids) and points (x, y, z in metres): over the scene's pose graph when the map has one, else the
Euclidean distance between boxes (0 when they overlap); every answer says which method it used.
``search_tags(text, k)`` finds tags by meaning (for maps whose prompt lists only the most-seen
tags); ``set_navigation_goal(target)`` turns a proposal (or a point) into a goal a robot can drive
to, with the path there from the start; ``list_tags()`` lists the vocabulary of the map.

Tags are looked up through ``tagmap.grounding.resolver``: exact after normalisation, else snapped to the
tag nearest by meaning above a documented cosine, else to the tag the word names in the tag
knowledge (a WordNet synonym, kind, parent or part: ``wardrobe`` -> ``closet``; results then carry
``requested`` and ``used``), else ``found: false`` with a ``reason``, ``candidates`` (the map's
tags that serve the word best, ``{tag, score}`` on the offline baseline's scale) and
``nearest_tags`` ranked by meaning. Every result is a JSON-serialisable dict; errors an LLM can
recover from are results too (``found: false`` or ``error``), never exceptions.

``tool_schemas()`` gives OpenAI Chat Completions function-tool definitions and ``call(name, args)``
validates (``tagmap.grounding.validation``) and dispatches a tool call (``args`` as the JSON string the
API delivers, or a dict), so an LLM client plugs in without glue.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tagmap.bounds import map_bounds, point_too_far
from tagmap.errors import TagmapError
from tagmap.grounding import answers
from tagmap.mapdir import artifacts
from tagmap.mapdir.artifact_checks import MAX_COORDINATE_M
from tagmap.posegraph import PoseGraph, route
from tagmap.tag_map import TagMap
from tagmap.tool_schemas import MAX_SEARCH_K, tool_schemas

N_NEAREST_TAGS = 5
MAX_PROPOSALS = 20  # per localize_tag result (the rest are counted, not listed)
MAX_LIST_TAGS = 500
MAX_RESULT_CHARS = 16_000

log = logging.getLogger("tagmap")


def _f(x: float) -> float:
    return float(round(float(x), 6))


def _box_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance between two boxes (lo, hi) or points; 0 when they overlap."""
    gap = np.maximum(0.0, np.maximum(b[0] - a[1], a[0] - b[1]))
    return float(np.linalg.norm(gap))


class TagMapTools:
    """Tool calls over one tag map, its proposals and (optionally) its pose graph."""

    def __init__(
        self,
        tag_map: TagMap,
        proposals: pa.Table | None = None,
        pose_graph: PoseGraph | None = None,
        params=None,
        map_dir: str | os.PathLike | None = None,
        resolver=None,
        frustum_index=None,
    ) -> None:
        """``proposals`` None: each tag is localized on first use with ``params`` (default ones),
        through one ``localization.index.FrustumIndex`` of the map (built on first use, or given:
        ``localization.build_index``).
        ``map_dir``: where the tag-embedding cache goes (none: embeddings stay in memory)."""
        from tagmap.localization import LocalizationOptions

        self.tag_map = tag_map
        self.params = params or LocalizationOptions()
        self.pose_graph = pose_graph
        self.map_dir = Path(map_dir) if map_dir is not None else None
        self._resolver = resolver
        self._frustum_index = frustum_index
        self._index_params = None  # the options the index was checked for (build_index)
        self._by_tag: dict[str, list[dict]] = {}
        self._precomputed = proposals is not None
        if proposals is not None:
            for row in artifacts.conform(proposals, "proposals").to_pylist():
                self._by_tag.setdefault(row["tag"], []).append(row)
            for rows in self._by_tag.values():
                rows.sort(key=lambda r: int(r["proposal_id"].rsplit("#", 1)[1]))
        self._start: np.ndarray | None = None
        self._start_viewpoint: str | None = None
        self.goal: dict | None = None
        self.path: dict | None = None
        self.localized: list[str] = []  # tags localize_tag found, in call order (no repeats)
        self._bounds: np.ndarray | None = None

    @classmethod
    def open(cls, map_dir: str | os.PathLike, params=None, precompute: bool | None = None) -> TagMapTools:
        """Load a map directory: the tag map, ``proposals.parquet`` when present (else proposals
        are computed lazily, with ``params`` or the manifest's localization parameters), and the
        pose graph when present (its ``mesh.ply`` is read on the first free-line test).

        ``precompute``: build the frustum index now (every kept viewpoint's frustum voxels, shared
        by all later ``localize_tag`` calls); None = only when there is no ``proposals.parquet``
        (the only case where queries need it)."""
        from tagmap.mapdir import integrity

        d = Path(map_dir)

        def read() -> TagMapTools:
            tm = artifacts.load_map(d)
            proposals_path = d / artifacts.PROPOSALS_FILE
            proposals = artifacts.read_proposals(proposals_path) if proposals_path.exists() else None
            from tagmap.grounding.paths import cache_dir

            graph = PoseGraph.load(d, mesh_cache_dir=lambda: cache_dir(d))
            runs = {"viewpoints.parquet + tags.parquet": tm.run_hash}
            if proposals is not None:
                runs[artifacts.PROPOSALS_FILE] = integrity.run_hash_of(proposals)
            if graph is not None:
                runs["pose_graph_*.parquet"] = graph.run_hash
            integrity.check_one_run(d, runs)  # one build: never viewpoints of one and proposals of another
            opts = params
            if opts is None:
                opts = _params_from_manifest(artifacts.read_manifest(d / artifacts.MANIFEST_FILE))
            return cls(tm, proposals, graph, opts, map_dir=d)

        tools = integrity.consistent(d, read)
        if precompute or (precompute is None and not tools._precomputed):
            tools.frustum_index  # noqa: B018 - built now, at load
        return tools

    @property
    def frustum_index(self):
        """The map's ``localization.index.FrustumIndex`` for ``self.params`` (built on first use,
        kept while it serves them: ``localization.build_index``)."""
        from tagmap.localization import build_index

        if self._frustum_index is None or self._index_params != self.params:
            self._frustum_index = build_index(self.tag_map, self.params, index=self._frustum_index)
            self._index_params = self.params
        return self._frustum_index

    # --- the resolver ------------------------------------------------------------------------------------
    @property
    def resolver(self):
        """The map's ``TagResolver`` (tags most-seen first; embedding cache beside the map)."""
        if self._resolver is None:
            from tagmap.grounding.paths import cache_dir
            from tagmap.grounding.resolver import TagResolver

            counts = self.tag_map.tag_counts()
            tags = list(counts) + [t for t in self.tag_map.unique_tags() if t not in counts]
            d = self.map_dir
            self._resolver = TagResolver(tags, (lambda: cache_dir(d)) if d is not None else None)
        return self._resolver

    # --- start of paths ----------------------------------------------------------------------------------
    def set_start(self, point: Any = None, viewpoint_id: str | None = None) -> None:
        """Where paths to a goal start: a point, a viewpoint's camera centre, or (neither) the
        first kept viewpoint."""
        from tagmap.errors import InputError

        if point is not None and viewpoint_id is not None:
            raise InputError("give a start point or a start viewpoint, not both")
        if viewpoint_id is not None:
            vps = self.tag_map.viewpoints
            if viewpoint_id not in vps:
                raise InputError(
                    f"--start-viewpoint {viewpoint_id!r}: no such viewpoint in the map "
                    f"(ids look like {vps.viewpoint_id[0]!r})"
                    if len(vps)
                    else "the map has no viewpoints"
                )
            self._start = vps.camera_centers[vps.row_of(viewpoint_id)].astype(np.float64)
            self._start_viewpoint = str(viewpoint_id)
            return
        if point is not None:
            p, err = self._point(point)
            if err:
                raise InputError(f"--start {point!r}: give three finite numbers x,y,z in metres")
            self._start, self._start_viewpoint = p, None
            return
        self._start, self._start_viewpoint = None, None

    @property
    def start(self) -> tuple[np.ndarray | None, str | None]:
        """(start point, its viewpoint id or None); default: the first kept viewpoint."""
        if self._start is not None:
            return self._start, self._start_viewpoint
        vps = self.tag_map.viewpoints
        kept = np.flatnonzero(vps.kept)
        if not len(kept):
            return None, None
        return vps.camera_centers[kept[0]].astype(np.float64), str(vps.viewpoint_id[kept[0]])

    @property
    def has_published_proposals(self) -> bool:
        """True when the proposals come from the map's proposals.parquet (not computed here)."""
        return self._precomputed

    def proposals_of(self, tag: str) -> list[dict]:
        """Every proposal row of the map's tag ``tag`` (exact name), ``tag#0`` first: the rows of
        proposals.parquet, or computed on first use with ``params`` for maps without one."""
        return self._proposals_of(tag)

    # --- helpers ---------------------------------------------------------------------------------------
    def _proposals_of(self, tag: str) -> list[dict]:
        if tag not in self._by_tag:
            if self._precomputed:
                self._by_tag[tag] = []
            else:
                from tagmap.localization import localize_tag as _localize_tag

                self._by_tag[tag] = _localize_tag(self.tag_map, tag, self.params, index=self.frustum_index).to_pylist()
        return self._by_tag[tag]

    def _not_in_map(self, tag: str, resolution=None) -> dict:
        res = resolution or self._resolve(tag)
        message = f"{tag!r} is not in the map"
        return {
            "found": False,
            "tag": tag,
            "message": message,
            "reason": message,
            "candidates": answers.candidates_for(self, str(tag)),
            "nearest_tags": res.nearest_tags(),
        }

    def resolve(self, tag: str):
        """How ``tag`` maps onto the map's vocabulary (a ``tagmap.grounding.resolver.Resolution``):
        exact, else by meaning above the snap threshold, else by the tag knowledge (the tag whose
        WordNet synonym, kind, parent or part ``tag`` is: ``method`` "synonym"), else not found."""
        return answers.resolve(self, str(tag), self.resolver.resolve(str(tag), N_NEAREST_TAGS))

    def _resolve(self, tag: str):
        return self.resolve(tag)

    def _region(self, region_id: str) -> tuple[np.ndarray | None, dict | None, dict | None]:
        """((lo, hi) box, proposal row, None) for a proposal id, or (None, None, error result)."""
        rid = str(region_id)
        tag, sep, k = rid.rpartition("#")
        res = self._resolve(tag) if sep and tag else None
        if res is None or not res.found:
            msg = f"{rid!r} is not a region of the map; regions are proposal ids from localize_tag, such as 'fridge#0'"
            out = {"found": False, "region": rid, "message": msg}
            if res is not None:
                out["nearest_tags"] = res.nearest_tags()
            return None, None, out
        rows = self._proposals_of(res.used)
        for r in rows:
            if r["proposal_id"] == f"{res.used}#{k}":
                return np.array([[r["xmin"], r["ymin"], r["zmin"]], [r["xmax"], r["ymax"], r["zmax"]]]), r, None
        ids = [r["proposal_id"] for r in rows][:MAX_PROPOSALS]
        return (
            None,
            None,
            {
                "found": False,
                "region": rid,
                "message": f"{rid!r} is not a region of the map; {res.used!r} has regions {ids}",
            },
        )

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
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.abs(a).max() > MAX_COORDINATE_M:
            shown = repr(p)[:120]
            return None, {
                "found": False,
                "message": f"point {shown} is not three finite numbers [x, y, z] in metres "
                f"(|v| <= {MAX_COORDINATE_M:g})",
            }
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
                out.update(
                    distance_m=_f(path.length_m),
                    reachable=True,
                    path={k: v for k, v in path.to_dict().items() if k != "reason"},
                )
            else:
                out.update(distance_m=None, reachable=False, message=path.reason)
            return out
        out.update(method="euclidean", distance_m=_f(euclid), reachable=True)
        return out

    # --- the tools -----------------------------------------------------------------------------------------
    def localize_tag(self, tag: str) -> dict:
        """Region proposals of a tag, most votes first; unknown tags list the nearest tags."""
        res = self._resolve(tag)
        if not res.found:
            return self._not_in_map(tag, res)
        resolved = res.used
        rows = self._proposals_of(resolved)
        props = []
        for r in rows[:MAX_PROPOSALS]:
            lo = [r["xmin"], r["ymin"], r["zmin"]]
            hi = [r["xmax"], r["ymax"], r["zmax"]]
            p = {
                "id": r["proposal_id"],
                "votes": int(r["votes"]),
                "level": _f(r["level"]),
                "box": {"min": [_f(v) for v in lo], "max": [_f(v) for v in hi]},
                "center": [_f((a + b) / 2) for a, b in zip(lo, hi)],
                "size": [_f(b - a) for a, b in zip(lo, hi)],
                "n_voxels": int(r["n_voxels"]),
            }
            if r.get("score") is not None and not (isinstance(r["score"], float) and math.isnan(r["score"])):
                p["score"] = _f(r["score"])
            props.append(p)
        out = {
            "found": True,
            "tag": resolved,
            "n_viewpoints": len(self.tag_map.observations(resolved).rows),
            "units": "m",
            "proposals": props,
        }
        if res.snapped:
            out.update(
                requested=str(tag),
                used=resolved,
                similarity=res.score,
                message=f"{tag!r} is not a tag of the map; used the nearest by meaning, {resolved!r}",
            )
        elif res.method == "synonym":
            out.update(
                requested=str(tag),
                used=resolved,
                message=f"{tag!r} is not a tag of the map; used {resolved!r}, which it names (tag knowledge)",
            )
        elif resolved != tag:
            out["matched"] = f"{tag!r} matched the map's tag {resolved!r}"
        if len(rows) > MAX_PROPOSALS:
            out.update(n_proposals=len(rows), truncated=True)
        if not props:
            out["message"] = f"{resolved!r} is in the map but no region was found (too few viewpoints agree)"
        if resolved not in self.localized:
            self.localized.append(resolved)
        return out

    def region_region_dist(self, r1: str, r2: str) -> dict:
        """Distance between two regions (proposal ids) in metres."""
        a, _, err = self._region(r1)
        if err:
            return err
        b, _, err = self._region(r2)
        if err:
            return err
        assert a is not None and b is not None  # no error: both boxes are known
        return self._distance(a, b, {"region_1": r1, "region_2": r2})

    def point_region_dist(self, p: Any, r: str) -> dict:
        """Distance from a point [x, y, z] (metres) to a region (proposal id)."""
        pt, err = self._point(p)
        if err:
            return err
        b, _, err = self._region(r)
        if err:
            return err
        assert pt is not None and b is not None  # no error: the point and the box are known
        return self._distance(np.stack([pt, pt]), b, {"point": [_f(v) for v in pt], "region": r})

    def list_tags(self) -> dict:
        """Every tag of the map with the number of (kept) viewpoints that saw it (most-seen first;
        at most ``MAX_LIST_TAGS``, the rest through ``search_tags``)."""
        counts = self.tag_map.tag_counts()
        out = {
            "n_tags": len(counts),
            "tags": [{"tag": t, "n_viewpoints": n} for t, n in list(counts.items())[:MAX_LIST_TAGS]],
        }
        if len(counts) > MAX_LIST_TAGS:
            out.update(truncated=True, message=f"the {MAX_LIST_TAGS} most-seen tags; find others with search_tags")
        return out

    def search_tags(self, text: str, k: int = 10) -> dict:
        """The ``k`` tags of the map that serve ``text`` best, by what they are (the tag knowledge)
        and mean: ``score`` on the offline baseline's scale, ``similarity`` the cosine of the names.
        ``found`` is false (with a ``reason``) when no tag of the map serves it."""
        return answers.search(self, str(text), max(1, min(int(k), MAX_SEARCH_K)))

    def navigation_goal(self, target: Any) -> dict:
        """The goal for a proposal id (or a point): where to stand, facing what, and the path there.

        Goal point: with a pose graph, the node ``PoseGraph.entry(box)`` picks (the nearest node with
        a free line to the box); without one, the camera centre of the kept viewpoint nearest to the
        box among those that saw the tag. ``yaw_rad``: heading about world +z from the goal point to
        the box centre (0 = +x, counter-clockwise). A point target is the goal point itself (or its
        entry node when the map has a graph).
        """
        if isinstance(target, str):
            box, row, err = self._region(target)
            if err:
                return err
            assert box is not None and row is not None
            tag, pid, votes = row["tag"], row["proposal_id"], int(row["votes"])
            box6 = np.r_[box[0], box[1]]
        else:
            pt, err = self._point(target)
            if err:
                return err
            assert pt is not None
            if (far := point_too_far(pt, self.bounds())) is not None:
                return far
            tag = pid = votes = None
            box6 = np.r_[pt, pt]
        centre = (box6[:3] + box6[3:]) / 2
        point, vid, method = None, None, None
        pg = self.pose_graph
        if pg is not None and pg.n_nodes:
            r, _leg = pg.entry(box6)
            if r is not None:
                point, vid, method = pg.positions[r].astype(np.float64), pg.viewpoint_ids[r], "pose_graph"
        if point is None and tag is not None:
            vps = self.tag_map.viewpoints
            rows = self.tag_map.observations(tag).rows
            if len(rows):
                c = vps.camera_centers[rows]
                d = np.linalg.norm(c - np.clip(c, box6[:3], box6[3:]), axis=1)
                best = int(rows[int(np.argmin(d))])
                point, vid, method = (
                    vps.camera_centers[best].astype(np.float64),
                    str(vps.viewpoint_id[best]),
                    "viewpoint",
                )
        if point is None:
            if tag is not None:
                return {
                    "found": False,
                    "target": target,
                    "message": f"no free-space point from which {pid!r} is reachable",
                }
            point, method = centre.copy(), "point"
        dxy = centre[:2] - point[:2]
        yaw = math.atan2(dxy[1], dxy[0]) if float(np.hypot(*dxy)) > 1e-6 else None
        goal = {
            "tag": tag,
            "proposal_id": pid,
            "box": [_f(v) for v in box6],
            "votes": votes,
            "point": [_f(v) for v in point],
            "viewpoint_id": vid,
            "yaw_rad": None if yaw is None else _f(yaw),
            "method": method,
        }
        if tag is None:  # a point: how far the goal is from it (the graph node or the point itself)
            goal["moved_m"] = _f(float(np.linalg.norm(point - box6[:3])))
        start, start_vid = self.start
        path, message = (None, None) if start is None else route(pg, start, point)
        if path is not None:
            path["start_viewpoint_id"] = start_vid
        out = {"found": True, "goal": goal, "path": path}
        if message:
            out["message"] = message
        return out

    def bounds(self) -> np.ndarray:
        """The map's box, (2, 3) lo and hi (``tagmap.bounds.map_bounds``)."""
        if self._bounds is None:
            graph = self.pose_graph.positions if self.pose_graph is not None and self.pose_graph.n_nodes else None
            regions = (r for rows in self._by_tag.values() for r in rows)
            self._bounds = map_bounds(self.tag_map.viewpoints.camera_centers, graph, regions)
        return self._bounds

    def set_navigation_goal(self, target: Any) -> dict:
        """Set the navigation goal to a proposal id (or a point); returns the goal and the path."""
        out = self.navigation_goal(target)
        if out.get("found"):
            self.goal, self.path = out["goal"], out["path"]
        return out

    # --- LLM plumbing --------------------------------------------------------------------------------------
    @staticmethod
    def tool_schemas(include_list_tags: bool = False, include_llm_tools: bool = False) -> list[dict]:
        """OpenAI Chat Completions ``tools`` entries (see the module function)."""
        return tool_schemas(include_list_tags, include_llm_tools)

    def _dispatch(self) -> dict[str, Callable[..., dict]]:
        return {
            "localize_tag": self.localize_tag,
            "region_region_dist": self.region_region_dist,
            "point_region_dist": self.point_region_dist,
            "list_tags": self.list_tags,
            "search_tags": self.search_tags,
            "set_navigation_goal": self.set_navigation_goal,
        }

    def call(self, name: str, arguments: str | dict | None = None) -> dict:
        """Run one tool call; ``arguments`` is the JSON string from the API, a dict, or None.
        Bad calls (unknown tool, bad JSON, wrong types or sizes) are ``{"error": ...}`` results."""
        from tagmap.grounding.validation import ArgumentError, validate

        tools = self._dispatch()
        if not isinstance(name, str) or name not in tools:
            return {"error": f"unknown tool {str(name)[:64]!r}; available: {sorted(tools)}"}
        schema = next(s["function"]["parameters"] for s in tool_schemas(True, True) if s["function"]["name"] == name)
        try:
            args = validate(name, arguments, schema)
        except ArgumentError as exc:
            return {"error": str(exc)}
        except Exception as exc:  # any input: errors are results (the contract), never exceptions
            return {"error": f"arguments of {name} could not be read: {type(exc).__name__}"}
        try:
            return tools[name](**args)
        except Exception as exc:  # a tool result, not a crash of the conversation
            log.warning("tool %s failed: %s: %s", name, type(exc).__name__, str(exc)[:300])
            return {"error": f"{name} failed: {type(exc).__name__}: {str(exc)[:300]}"}

    def call_json(self, name: str, arguments: str | dict | None = None) -> str:
        """``call`` serialised (bounded to ``MAX_RESULT_CHARS``), the content of a ``tool`` message."""
        return self.result_json(self.call(name, arguments))

    @staticmethod
    def result_json(result: dict) -> str:
        """A tool result as strict JSON text (non-finite numbers become null) of at most about
        ``MAX_RESULT_CHARS`` characters; never raises."""
        try:
            text = json.dumps(_strict(result), allow_nan=False, default=str)
        except (TypeError, ValueError, RecursionError) as exc:
            text = json.dumps({"error": f"the result could not be written as JSON ({type(exc).__name__})"})
        if len(text) > MAX_RESULT_CHARS:
            text = json.dumps(
                {
                    "truncated": True,
                    "message": f"the result had {len(text)} characters; here are the first {MAX_RESULT_CHARS // 2}",
                    "head": text[: MAX_RESULT_CHARS // 2],
                }
            )
        return text


def _strict(value: Any, depth: int = 0) -> Any:
    """``value`` with NaN / inf replaced by None (numpy numbers as Python numbers), for strict JSON."""
    if depth > 32:
        return str(value)[:200]
    if isinstance(value, dict):
        return {str(k): _strict(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v, depth + 1) for v in value]
    if isinstance(value, np.ndarray):
        return _strict(value.tolist(), depth + 1)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def map_localization_options(map_dir: str | os.PathLike):
    """The localization options a map directory records (manifest ``parameters.proposals``), else
    the defaults: what its proposals.parquet was made with, and what a map without one uses."""
    return _params_from_manifest(artifacts.read_manifest(Path(map_dir) / artifacts.MANIFEST_FILE))


def _params_from_manifest(manifest: dict | None):
    from tagmap.localization import LocalizationOptions

    params = manifest.get("parameters") if isinstance(manifest, dict) else None
    params = params if isinstance(params, dict) else {}  # a hand-written manifest may hold anything
    for key in ("proposals", "localize", "localization"):  # the pipeline's stage name first
        if isinstance(params.get(key), dict):
            try:
                return LocalizationOptions.from_dict(params[key], ignore_unknown=True)
            except TagmapError:
                break
    return LocalizationOptions()
