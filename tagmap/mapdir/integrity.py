"""A published map is one unit: the run hash in every Parquet file, the manifest's file hashes, and
the checks every loader makes (docs/verify.md).

Publishing (``tagmap.mapdir.publish.publish_map``) stamps the run's hash into the ``tagmap`` metadata of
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

from tagmap.errors import InputError, SchemaError
from tagmap.mapdir.workspace import MANIFEST_FILE, SCENE_RECORD

RUN_HASH_KEY = "run_hash"
READ_MAJOR = 1  # the newest major schema version (manifest, artifacts) this tagmap reads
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
def read_manifest(path: str | os.PathLike) -> dict | None:
    """``manifest.json`` as a dict, None when there is none. A manifest that is there but is not a
    JSON object of a schema version this tagmap reads (``[]``, ``null``, nested too deeply to read,
    a FIFO) is refused in one line: never taken for an absent one."""
    from tagmap.files import read_json

    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return None
    fix = "rebuild the map (or remove manifest.json: a map without one loads without consistency checks)"
    manifest = read_json(path, fix)
    if not isinstance(manifest, dict):
        raise InputError(f"{path}: holds a JSON {_json_kind(manifest)}, not an object; {fix}")
    version = manifest.get("schema_version", "1.0")
    major = (
        schema_major(str(version)) if isinstance(version, (str, int, float)) and not isinstance(version, bool) else None
    )
    if major is None:
        raise InputError(f"{path}: schema_version {str(version)[:40]!r} is not MAJOR.MINOR; {fix}")
    if major > READ_MAJOR:
        raise SchemaError(f"{path}: manifest schema version {version} is newer than this tagmap reads; upgrade tagmap")
    return manifest


def _json_kind(value: Any) -> str:
    return {list: "list", str: "string", int: "number", float: "number", bool: "boolean"}.get(type(value), "null")


def schema_major(version: str) -> int | None:
    """The major number of a ``MAJOR.MINOR`` schema version, None when it is not one."""
    head = version.split(".")[0]
    return int(head) if head.isdigit() and len(head) < 6 else None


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
    manifest = read_manifest(path.parent / MANIFEST_FILE)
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
    files = listed_files(read_manifest(p.parent / MANIFEST_FILE))
    if files is None or p.name not in files:
        return
    check_file(p, read_regular(p, "rebuild the map"), manifest_run_hash(read_manifest(p.parent / MANIFEST_FILE)))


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
        manifest = read_manifest(d / MANIFEST_FILE)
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
