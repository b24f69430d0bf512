"""A published map is one unit: the run hash in every Parquet file, the manifest's file hashes, and
the checks every loader makes (docs/verify.md).

Publishing (``tagmap.workspace.publish_map``) stamps the run's hash into the ``tagmap`` metadata of
every Parquet file it publishes and writes ``manifest.json`` last, listing each published file's
sha256 and size (``files``) and the ``run_hash``. A reader then checks what it reads:

- a file the manifest lists must have the listed size and sha256, and carry the manifest's run hash;
- the tables one reader combines (viewpoints + tags, proposals, pose graph) must carry one run hash;
- a map without a manifest (written by another tool) loads with a warning; files that carry a run
  hash in an OUT of the pipeline without a manifest are an interrupted first publish: refused.

Every refusal is one :class:`MixedMapError` line that says how to rebuild. While a build is
publishing into the folder (its lock says so), readers wait for it (``PUBLISH_WAIT_S``) instead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from tagmap.errors import InputError

RUN_HASH_KEY = "run_hash"
MANIFEST_FILE = "manifest.json"
SCENE_RECORD = "tagmap-scene.json"  # the pipeline's OUT marker (tagmap.workspace.SCENE_RECORD)
PUBLISH_WAIT_S = 10.0
_POLL_S = 0.05

log = logging.getLogger("tagmap")
_warned: set[tuple[str, str]] = set()
T = TypeVar("T")


class MixedMapError(InputError):
    """The files of a map directory do not belong to one published build (or were edited)."""


# --- hashes -------------------------------------------------------------------------------------------
def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_entry(path: str | os.PathLike) -> dict[str, Any]:
    """What the manifest lists for one published file: its sha256 and its size in bytes."""
    return {"sha256": sha256_file(path), "bytes": os.path.getsize(path)}


# --- the manifest's view ------------------------------------------------------------------------------
def read_manifest_quiet(map_dir: Path) -> dict | None:
    """The manifest as a dict, None when absent; unreadable JSON raises one line."""
    from tagmap.mapdir.artifacts import read_manifest

    return read_manifest(map_dir / MANIFEST_FILE)


def listed_files(manifest: Mapping | None) -> dict[str, dict] | None:
    """``manifest["files"]`` (name -> {sha256, bytes}), or None for manifests without file hashes."""
    if not isinstance(manifest, Mapping):
        return None
    files = manifest.get("files")
    if not isinstance(files, Mapping):
        return None
    return {str(k): dict(v) for k, v in files.items() if isinstance(v, Mapping)}


def manifest_run_hash(manifest: Mapping | None) -> str | None:
    value = manifest.get(RUN_HASH_KEY) if isinstance(manifest, Mapping) else None
    return str(value) if value else None


def rebuild_hint(map_dir: str | os.PathLike, manifest: Mapping | None = None) -> str:
    """How to rebuild the map in ``map_dir`` (one clause: the command, with the scene folder)."""
    d = Path(map_dir)
    scene = None
    if isinstance(manifest, Mapping) and isinstance(manifest.get("scene"), Mapping):
        scene = manifest["scene"].get("scene_dir")
    if scene is None:
        try:
            scene = json.loads((d / SCENE_RECORD).read_text()).get("scene_dir")
        except (OSError, ValueError, AttributeError):
            scene = None
    where = scene or "SCENE"
    return (
        f"rebuild it: luigi --module pipeline BuildTagMap --scene-dir {where} --out-dir {d} --local-scheduler "
        "(with your build's parameters)"
    )


def warn_once(map_dir: str | os.PathLike, kind: str, message: str) -> None:
    key = (str(Path(map_dir).resolve()), kind)
    if key not in _warned:
        _warned.add(key)
        log.warning("%s", message)


# --- per-file and cross-file checks --------------------------------------------------------------------
def check_file(path: Path, data: bytes, run_hash: str | None) -> None:
    """Check one published file (its bytes ``data`` and the run hash in its metadata) against the
    manifest beside it; a folder without a manifest, or one that does not list the file, passes
    here (the map-level checks decide)."""
    manifest = read_manifest_quiet(path.parent)
    files = listed_files(manifest)
    if files is None:
        return
    expected_run = manifest_run_hash(manifest)
    entry = files.get(path.name)
    if entry is None:
        if run_hash is not None and expected_run is not None and run_hash != expected_run:
            raise MixedMapError(
                f"{path}: is from build {run_hash}, not part of the published map (manifest.json lists build "
                f"{expected_run} and not this file); {rebuild_hint(path.parent, manifest)}"
            )
        return
    if len(data) != entry.get("bytes") or sha256_bytes(data) != entry.get("sha256"):
        what = (
            f"{len(data)} bytes, manifest.json lists {entry.get('bytes')}"
            if len(data) != entry.get("bytes")
            else "its sha256 differs from the one manifest.json lists"
        )
        raise MixedMapError(
            f"{path}: does not match manifest.json ({what}: the map was changed, or a build was interrupted while "
            f"publishing); {rebuild_hint(path.parent, manifest)}"
        )
    if expected_run is not None and run_hash != expected_run:
        raise MixedMapError(
            f"{path}: carries build {run_hash} but manifest.json is of build {expected_run}; "
            f"{rebuild_hint(path.parent, manifest)}"
        )


def check_file_on_disk(path: str | os.PathLike) -> None:
    """``check_file`` for a published file read by another library (open3d reads ``mesh.ply``)."""
    from tagmap.files import read_regular

    p = Path(path)
    files = listed_files(read_manifest_quiet(p.parent))
    if files is None or p.name not in files:
        return
    check_file(p, read_regular(p, "rebuild the map"), manifest_run_hash(read_manifest_quiet(p.parent)))


def check_one_run(map_dir: str | os.PathLike, run_hashes: Mapping[str, str | None]) -> str | None:
    """The tables one reader combines must come from one build: ``run_hashes`` maps each file name
    to the run hash its metadata carries (None: written by another tool). Returns that hash."""
    d = Path(map_dir)
    stamped = {n: h for n, h in run_hashes.items() if h}
    if len(set(stamped.values())) > 1:
        detail = ", ".join(f"{n} from build {h}" for n, h in sorted(stamped.items()))
        raise MixedMapError(f"{d}: mixed map ({detail}); {rebuild_hint(d)}")
    run = next(iter(stamped.values()), None)
    if (d / MANIFEST_FILE).is_file():
        manifest = read_manifest_quiet(d)
        if listed_files(manifest) is None:
            warn_once(
                d,
                "no-file-hashes",
                f"{d}: manifest.json lists no file hashes (written by an older tagmap or by hand); "
                "its files cannot be checked for consistency",
            )
        return run
    if run is not None and (d / SCENE_RECORD).is_file():
        raise MixedMapError(
            f"{d}: incomplete map (its files carry build {run} but there is no manifest.json: a build was "
            f"interrupted while publishing); {rebuild_hint(d)}"
        )
    warn_once(
        d,
        "no-manifest",
        f"{d}: no manifest.json (a map written by another tool?); loading it without consistency checks",
    )
    return run


# --- waiting for a build that is publishing -------------------------------------------------------------
def publishing_now(map_dir: str | os.PathLike) -> bool:
    """A live build is publishing into ``map_dir`` right now (its lock says so)."""
    from tagmap.mapdir import buildlock

    try:
        return buildlock.publishing(map_dir)
    except OSError:
        return False


def consistent(map_dir: str | os.PathLike, read: Callable[[], T], wait_s: float = PUBLISH_WAIT_S) -> T:
    """``read()`` of a map, retried while a build is publishing into it (at most ``wait_s``); a
    mixed map found when nobody is publishing is refused at once (the error of ``read``)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return read()
        except MixedMapError:
            if time.monotonic() >= deadline or not publishing_now(map_dir):
                raise
        time.sleep(_POLL_S)


# --- verify: every check of a map directory --------------------------------------------------------------
def verify_map(map_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """Every check ``tagmap verify`` prints: ``{"check", "ok", "message"}`` per check, in order."""
    from tagmap.mapdir import artifacts

    d = Path(map_dir)
    checks: list[dict[str, Any]] = []

    def add(name: str, ok: bool, message: str) -> None:
        checks.append({"check": name, "ok": bool(ok), "message": message})

    if not d.is_dir():
        add("map folder", False, f"{d}: not a folder")
        return checks
    try:
        manifest = read_manifest_quiet(d)
    except InputError as exc:
        add("manifest.json", False, str(exc))
        manifest = None
    files = listed_files(manifest)
    run = manifest_run_hash(manifest)
    if manifest is None and not checks:
        add("manifest.json", False, f"{d / MANIFEST_FILE}: missing; the map's files cannot be checked")
    elif manifest is not None:
        if files is None:
            add("manifest.json", False, "lists no file hashes (an older tagmap or written by hand); rebuild the map")
        else:
            add("manifest.json", True, f"build {run}, {len(files)} files listed")
    for name, entry in sorted((files or {}).items()):
        p = d / name
        if not p.is_file():
            add(name, False, f"{p}: missing (the manifest lists it)")
            continue
        size = p.stat().st_size
        if size != entry.get("bytes"):
            add(name, False, f"{size} bytes, the manifest lists {entry.get('bytes')}")
            continue
        if sha256_file(p) != entry.get("sha256"):
            add(name, False, "sha256 differs from the manifest's")
            continue
        stamped = parquet_run_hash(p) if name.endswith(".parquet") else None
        if name.endswith(".parquet") and stamped != run:
            add(name, False, f"carries build {stamped}, the manifest build {run}")
            continue
        add(name, True, f"{size} bytes, sha256 {entry['sha256'][:12]}" + (f", build {stamped}" if stamped else ""))
    loaders: list[tuple[str, Callable[[], Any]]] = [
        ("load_map", lambda: artifacts.load_map(d)),
        ("proposals", lambda: artifacts.read_proposals(d / artifacts.PROPOSALS_FILE)),
        ("pose graph", lambda: artifacts.read_pose_graph(d)),
    ]
    for name, fn in loaders:
        if name == "proposals" and not (d / artifacts.PROPOSALS_FILE).exists():
            continue
        if name == "pose graph" and not (d / artifacts.POSE_GRAPH_NODES_FILE).exists():
            continue
        try:
            fn()
        except InputError as exc:
            add(name, False, str(exc))
        else:
            add(name, True, "loads, values valid")
    checks.extend(geometry_checks(manifest))
    return checks


def geometry_checks(manifest: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The manifest's metric scale and geometry report as ``verify`` lines: facts and warnings
    (``"warning": true``), never failures (a build with a geometry error was never published)."""
    out: list[dict[str, Any]] = []
    if not manifest:
        return out
    metric = manifest.get("metric_scale")
    if isinstance(metric, Mapping):
        out.append({"check": "metric scale", "ok": True, "message": describe_metric_scale(metric)})
        warning = (metric.get("check") or {}).get("warning") if isinstance(metric.get("check"), Mapping) else None
        if warning:
            out.append({"check": "metric scale", "ok": True, "warning": True, "message": str(warning)})
    geometry = manifest.get("geometry")
    if isinstance(geometry, Mapping):
        out.append({"check": "geometry", "ok": True, "message": describe_geometry(geometry)})
        for w in geometry.get("warnings") or []:
            out.append({"check": "geometry", "ok": True, "warning": True, "message": str(w)})
    return out


def describe_metric_scale(metric: Mapping[str, Any]) -> str:
    """``0.1658 m per unit, prior (camera height), +/- 11 %``."""
    value, source = metric.get("value"), metric.get("source")
    cues = [str(c.get("cue")) for c in metric.get("cues") or [] if isinstance(c, Mapping)]
    unc = metric.get("uncertainty")
    text = f"{value:.4g} m per unit" if isinstance(value, (int, float)) else "unknown"
    text += f", {source}" + (f" ({', '.join(cues)})" if cues else "")
    return text + (f", +/- {100 * unc:.1f} %" if isinstance(unc, (int, float)) else "")


def describe_geometry(g: Mapping[str, Any]) -> str:
    """``25/25 frames posed, reprojection 0.62 px, 4.1 m across, cameras 1.41 m above the floor``."""
    parts = [f"{g.get('n_registered')}/{g.get('n_frames')} frames posed"]
    if g.get("median_reprojection_error_px") is not None:
        parts.append(f"reprojection {g['median_reprojection_error_px']:.2f} px")
    if g.get("focal_spread") is not None:
        parts.append(f"focal spread {g['focal_spread']:.2f}x")
    if g.get("scene_extent_m") is not None:
        parts.append(f"{g['scene_extent_m']:.1f} m across")
    if g.get("camera_to_floor_m") is not None:
        parts.append(f"cameras {g['camera_to_floor_m']:.2f} m above the floor")
    return ", ".join(parts)


def parquet_run_hash(path: str | os.PathLike) -> str | None:
    """The run hash in a Parquet file's ``tagmap`` metadata (None: none, or not tagmap's)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tagmap.files import local_path

    try:
        meta = pq.read_schema(local_path(path)).metadata or {}
        info = json.loads(meta.get(b"tagmap", b"{}"))
    except (pa.ArrowException, OSError, ValueError):
        return None
    value = info.get(RUN_HASH_KEY) if isinstance(info, dict) else None
    return str(value) if value else None


def stamped(names: Iterable[str], tables: Iterable[Any]) -> dict[str, str | None]:
    """File name -> the run hash each loaded table carries (``run_hash_of``)."""
    return {n: run_hash_of(t) for n, t in zip(names, tables)}


def run_hash_of(table: Any) -> str | None:
    """The run hash a loaded table (pyarrow) or tag map carries, if any."""
    value = getattr(table, "run_hash", None)
    if value is None and hasattr(table, "schema"):
        meta = table.schema.metadata or {}
        try:
            info = json.loads(meta.get(b"tagmap", b"{}"))
        except ValueError:
            info = {}
        value = info.get(RUN_HASH_KEY) if isinstance(info, dict) else None
    return str(value) if value else None
