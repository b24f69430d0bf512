"""Questions across many maps: ``find`` a tag's proposals in every map below a folder, optionally
near another tag, and a ``catalog`` with one row per (scene, tag) for DuckDB, pandas or Polars.

A map directory is a folder holding ``manifest.json``, or ``viewpoints.parquet`` and
``tags.parquet`` at its top; the walk never enters ``stages/`` (pipeline intermediates) nor hidden
folders. A map's scene name is its path below the root (POSIX separators; the root's own name
when the root is a map). Tags are matched by normalised name (case, underscores and runs of
spaces do not matter): no model is loaded, whatever the number of maps. A map without
``proposals.parquet`` is localized on the fly with its own localization parameters.

The distance of ``near`` is the tool API's ``region_region_dist`` (over the map's pose graph when
it has one, else the Euclidean distance between boxes, 0 when they overlap): the result names the
method. New JSON uses ``box: [xmin, ymin, zmin, xmax, ymax, zmax]``.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tagmap.errors import InputError, TagmapError
from tagmap.files import read_regular
from tagmap.mapdir import artifacts
from tagmap.viz.scene import map_localization_params, normalise_tag

SKIP_DIRS = {"stages"}
CATALOG_FILE = "catalog.parquet"


def is_map_dir(names: set[str] | list[str]) -> bool:
    names = set(names)
    return artifacts.MANIFEST_FILE in names or {artifacts.VIEWPOINTS_FILE, artifacts.TAGS_FILE} <= names


def iter_map_dirs(root: str | os.PathLike, unreadable: list[tuple[str, str]] | None = None) -> Iterator[Path]:
    """Every map directory at or below ``root``, in sorted order (never inside ``stages/``);
    folders that cannot be listed are added to ``unreadable`` as (path below root, why)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder; give the folder that holds your map directories")

    def onerror(exc: OSError) -> None:
        if unreadable is not None:
            where = Path(exc.filename or root)
            rel = where.relative_to(root).as_posix() if where.is_relative_to(root) else str(where)
            unreadable.append((rel, f"folder cannot be read ({exc.strerror or exc}); skipped with what is below it"))

    for dirpath, dirnames, filenames in os.walk(root, onerror=onerror, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.startswith("."))
        if is_map_dir(filenames):
            yield Path(dirpath)


def _map_dirs(root: Path, skipped: list[tuple[str, str]]) -> list[Path]:
    """The map directories below ``root`` (unreadable folders go to ``skipped``); none: one line."""
    dirs = list(iter_map_dirs(root, skipped))
    if not dirs:
        unread = f"; {len(skipped)} folders below it could not be read" if skipped else ""
        raise InputError(
            f"{root}: no map directories below it (folders with manifest.json, or viewpoints.parquet and "
            f"tags.parquet){unread}"
        )
    return dirs


def scene_name(root: Path, map_dir: Path) -> str:
    rel = map_dir.relative_to(root).as_posix()
    return root.resolve().name if rel == "." else rel


@dataclass
class MapEntry:
    """A map directory opened lazily for the questions asked of it."""

    root: Path
    map_dir: Path
    _tags: list[str] | None = None
    _tm: Any = None
    _manifest: Any = False
    _proposals: pa.Table | None = None
    _localized: dict[str, pa.Table] = field(default_factory=dict)
    localized_on_the_fly: bool = False

    @property
    def scene(self) -> str:
        return scene_name(self.root, self.map_dir)

    @property
    def has_proposals_file(self) -> bool:  # a FIFO or folder of that name is there too: refused when read
        return (self.map_dir / artifacts.PROPOSALS_FILE).exists()

    def manifest(self) -> dict | None:
        if self._manifest is False:
            self._manifest = artifacts.read_manifest(self.map_dir / artifacts.MANIFEST_FILE)
        return self._manifest

    def tag_names(self) -> list[str]:
        """The distinct tags of tags.parquet (read as one column)."""
        if self._tags is None:
            path = self.map_dir / artifacts.TAGS_FILE
            if not path.exists():
                raise InputError(f"{path}: not found; the map directory is incomplete (rebuild it)")
            data = read_regular(path, "the map directory needs tags.parquet as a file (rebuild it)")
            try:
                col = pq.read_table(pa.BufferReader(data), columns=["tag"]).column("tag")
            except (pa.ArrowInvalid, OSError, KeyError) as exc:
                raise InputError(f"{path}: not a readable tags.parquet ({exc})") from None
            self._tags = sorted(str(t) for t in col.unique().to_pylist() if t is not None)
        return self._tags

    def matching(self, tag: str) -> list[str]:
        want = normalise_tag(tag)
        return [t for t in self.tag_names() if normalise_tag(t) == want]

    def tag_map(self):
        if self._tm is None:
            self._tm = artifacts.load_map(self.map_dir)
        return self._tm

    def proposals_table(self, tags: list[str]) -> pa.Table:
        """Proposal rows of ``tags`` (from proposals.parquet, else localized now)."""
        import pyarrow.compute as pc

        if self.has_proposals_file:
            if self._proposals is None:
                self._proposals = artifacts.read_proposals(self.map_dir / artifacts.PROPOSALS_FILE)
            return self._proposals.filter(
                pc.is_in(self._proposals.column("tag"), value_set=pa.array(tags, pa.string()))
            )
        from tagmap.localization import localize_all

        todo = [t for t in tags if t not in self._localized]
        if todo:
            tm = self.tag_map()
            table = localize_all(tm, map_localization_params(self.manifest()), tags=[t for t in todo if t in tm])
            for t in todo:
                self._localized[t] = table.filter(pc.equal(table.column("tag"), t))
            self.localized_on_the_fly = True
        parts = [self._localized[t] for t in tags]
        if not parts:
            from tagmap.localization import empty_proposals

            return empty_proposals()
        return pa.concat_tables(parts)


def _box(row: dict) -> list[float]:
    return [round(float(row[c]), 6) for c in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")]


def _rank(pid: str) -> int:
    try:
        return int(pid.rsplit("#", 1)[1])
    except (IndexError, ValueError):
        return 1 << 30


@dataclass
class FindResult:
    matches: list[dict]
    n_maps: int
    n_maps_with_tag: int
    n_localized: int
    skipped: list[tuple[str, str]]


def find(
    root: str | os.PathLike, tag: str, near: str | None = None, within_m: float | None = None, progress: bool = False
) -> FindResult:
    """Proposals of ``tag`` in every map below ``root``; with ``near``, each with its nearest
    proposal of ``near`` (``region_region_dist``), kept only within ``within_m`` metres when given."""
    if within_m is not None and near is None:
        raise InputError("--within-m needs --near TAG2: within how many metres of which tag?")
    if within_m is not None and not (within_m >= 0 and math.isfinite(within_m)):
        raise InputError(f"--within-m must be a distance >= 0 in metres (got {within_m})")
    if not normalise_tag(tag):
        raise InputError("TAG is empty; give a tag such as 'fridge'")
    visited, n_maps, skipped = _each_map(Path(root), "find", progress, lambda e: _find_in_map(e, tag, near, within_m))
    found = [(entry, rows) for entry, rows in visited if rows is not None]
    matches = [row for _, rows in found for row in rows]
    localized = sum(int(entry.localized_on_the_fly) for entry, _ in found)
    return FindResult(matches, n_maps, len(found), localized, skipped)


def _each_map(
    root: Path, desc: str, progress: bool, visit: Callable[[MapEntry], Any]
) -> tuple[list[tuple[MapEntry, Any]], int, list[tuple[str, str]]]:
    """``visit`` every map directory below ``root`` (a progress bar on stderr when asked): the
    maps with what ``visit`` returned, the number of maps, and the (scene, reason) of the maps
    skipped, unreadable ones and those whose ``visit`` raised a TagmapError."""
    skipped: list[tuple[str, str]] = []
    dirs = _map_dirs(root, skipped)
    iterator: Any = dirs
    if progress:
        from tqdm import tqdm

        iterator = tqdm(dirs, desc=desc, unit="map", file=sys.stderr)
    visited: list[tuple[MapEntry, Any]] = []
    for d in iterator:
        entry = MapEntry(root, d)
        try:
            visited.append((entry, visit(entry)))
        except TagmapError as exc:
            skipped.append((entry.scene, str(exc)))
    return visited, len(dirs), skipped


def _find_in_map(entry: MapEntry, tag: str, near: str | None, within_m: float | None) -> list[dict] | None:
    tags = entry.matching(tag)
    if not tags:
        return None
    near_tags = entry.matching(near) if near else []
    if near and not near_tags:
        return []  # nothing can be near a tag the map does not have
    table = entry.proposals_table(sorted(set(tags) | set(near_tags)))
    rows = table.to_pylist()
    own = sorted((r for r in rows if r["tag"] in tags), key=lambda r: (r["tag"], _rank(r["proposal_id"])))
    out = []
    base = {"scene": entry.scene, "map_dir": str(entry.map_dir.resolve())}

    def match(r: dict, near_match: dict | None) -> dict:
        return {
            **base,
            "tag": r["tag"],
            "proposal_id": r["proposal_id"],
            "box": _box(r),
            "votes": int(r["votes"]),
            "near": near_match,
        }

    if not near:
        return [match(r, None) for r in own]
    others = [r for r in rows if r["tag"] in near_tags and r["proposal_id"] not in {o["proposal_id"] for o in own}]
    if not own or not others:
        return []
    tools = _tools_for(entry, table)
    for r in own:
        best = None
        for o in others:
            d = tools.region_region_dist(r["proposal_id"], o["proposal_id"])
            if not d.get("found") or d.get("distance_m") is None:
                continue
            if best is None or d["distance_m"] < best["distance_m"]:
                best = {"proposal_id": o["proposal_id"], "distance_m": float(d["distance_m"]), "method": d["method"]}
        if best is None or (within_m is not None and best["distance_m"] > within_m):
            continue
        out.append(match(r, best))
    return out


def _tools_for(entry: MapEntry, proposals: pa.Table):
    """The tool API over this map (its pose graph, with the mesh for free-line tests, when present)."""
    from tagmap.posegraph import PoseGraph
    from tagmap.tools import TagMapTools

    return TagMapTools(
        entry.tag_map(), proposals, PoseGraph.load(entry.map_dir), map_localization_params(entry.manifest())
    )


# --- catalog -------------------------------------------------------------------------------------------------
def _manifest_fields(m: dict | None) -> dict:
    m = m if isinstance(m, dict) else {}

    def sub(key: str) -> dict:
        v = m.get(key)
        return v if isinstance(v, dict) else {}

    up = sub("conventions").get("world_up")
    if isinstance(up, dict):
        up = up.get("vector")
    tagger = sub("tagger")
    scale = sub("scale")
    return {
        "tagmap_version": m.get("tagmap_version"),
        "created_utc": m.get("created_utc"),
        "run_hash": m.get("run_hash") if isinstance(m.get("run_hash"), str) else None,
        "tagger": tagger.get("id") or tagger.get("name"),
        "input_format": sub("scene").get("input_format"),
        "world_up": None if up in (None, "unknown") else json.dumps(up),
        "scale_source": scale.get("scale_source") or scale.get("source"),
    }


def catalog_rows(entry: MapEntry, localize: bool = True) -> list[dict]:
    tm = entry.tag_map()
    vt = tm.viewpoints
    counts_all = tm.tag_counts(kept_only=False)
    counts_kept = tm.tag_counts()
    props: dict[str, list[dict]] = {}
    source = "proposals.parquet" if entry.has_proposals_file else ("localized" if localize else "none")
    if entry.has_proposals_file or localize:
        tags = sorted(counts_all)
        for r in entry.proposals_table(tags).to_pylist():
            props.setdefault(r["tag"], []).append(r)
    graph = (entry.map_dir / artifacts.POSE_GRAPH_NODES_FILE).is_file()
    mesh = (entry.map_dir / artifacts.MESH_FILE).is_file()
    mf = _manifest_fields(entry.manifest())
    rows = []
    for tag in sorted(counts_all):
        obs = tm.observations(tag)
        conf = obs.confidence[np.isfinite(obs.confidence)]
        plist = sorted(props.get(tag, []), key=lambda r: _rank(r["proposal_id"]))
        best = plist[0] if plist else None
        row = {
            "scene": entry.scene,
            "map_dir": str(entry.map_dir.resolve()),
            "tag": tag,
            "tag_normalised": normalise_tag(tag),
            "n_viewpoints": int(counts_kept.get(tag, 0)),
            "n_viewpoints_all": int(counts_all[tag]),
            "mean_confidence": float(conf.mean()) if len(conf) else None,
            "n_proposals": len(plist) if source != "none" else None,
            "best_proposal_id": best["proposal_id"] if best else None,
            "best_votes": int(best["votes"]) if best else None,
            **{
                f"best_{c}": (float(best[c]) if best else None)
                for c in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
            },
            "map_n_viewpoints": int(len(vt)),
            "map_n_kept": int(vt.kept.sum()),
            "map_n_tags": int(len(tm)),
            "proposals_source": source,
            "has_pose_graph": graph,
            "has_mesh": mesh,
            **mf,
        }
        rows.append(row)
    return rows


def catalog(root: str | os.PathLike, localize: bool = True, progress: bool = False) -> tuple[pa.Table, dict]:
    """One row per (scene, tag) of every map below ``root`` (``schemas/catalog.schema.json``)."""
    visited, n_maps, skipped = _each_map(Path(root), "catalog", progress, lambda e: catalog_rows(e, localize))
    rows = [row for _, map_rows in visited for row in map_rows]
    localized = sum(int(entry.localized_on_the_fly) for entry, _ in visited)
    table = artifacts.conform(pa.Table.from_pylist(rows, schema=artifacts.arrow_schema("catalog")), "catalog")
    return table, {"n_maps": n_maps, "n_rows": table.num_rows, "n_localized": localized, "skipped": skipped}


def write_catalog(path: str | os.PathLike, table: pa.Table) -> Path:
    return artifacts.write_table(path, table, "catalog")
