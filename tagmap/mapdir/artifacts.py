"""Reading and writing the artifacts of a map directory (docs/artifacts.md).

A map directory holds ``viewpoints.parquet`` and ``tags.parquet`` (the tag map itself), and
optionally ``proposals.parquet``, ``pose_graph_nodes.parquet``, ``pose_graph_edges.parquet``,
``mesh.ply`` and ``manifest.json``. The column contract of each Parquet file is
``schemas/<artifact>.schema.json``; every file tagmap writes carries that definition under the
``tagmap`` key of its Parquet schema metadata. Files written by other tools load when they have
the required columns (types are cast, optional columns filled with their defaults); a file of a
newer major schema version is refused with a clear message. Every write is atomic.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import tagmap
from tagmap.errors import InputError, SchemaError
from tagmap.mapdir import integrity
from tagmap.mapdir.atomic import atomic_path, json_default, write_text_atomic
from tagmap.mapdir.integrity import READ_MAJOR, read_manifest, schema_major
from tagmap.mapdir.workspace import MANIFEST_FILE
from tagmap.resources import schemas_dir
from tagmap.tag_map import TagMap
from tagmap.viewpoints import COLUMN_ORDER, ViewpointTable

SCHEMA_DIR = schemas_dir()
METADATA_KEY = b"tagmap"

VIEWPOINTS_FILE = "viewpoints.parquet"
TAGS_FILE = "tags.parquet"
PROPOSALS_FILE = "proposals.parquet"
POSE_GRAPH_NODES_FILE = "pose_graph_nodes.parquet"
POSE_GRAPH_EDGES_FILE = "pose_graph_edges.parquet"
MESH_FILE = "mesh.ply"

CONVENTIONS = {
    "pose": "T_world_cam: camera-to-world 4x4, row-major",
    "camera_axes": "OpenCV: x right, y down, z forward",
    "pixel_centers": "top-left pixel centre at (0.5, 0.5) (COLMAP)",
    "world_up": "unknown",
    "document": "docs/conventions.md",
}
UNITS = {"length": "m", "angle": "rad", "depth": "m", "confidence": "probability in [0, 1]"}

_TYPES = {
    "string": pa.string(),
    "float64": pa.float64(),
    "float32": pa.float32(),
    "int32": pa.int32(),
    "bool": pa.bool_(),
    "binary": pa.binary(),
    "fixed_size_list<float64>[16]": pa.list_(pa.float64(), 16),
}


@functools.cache
def load_schema(artifact: str) -> dict:
    """The versioned schema document of an artifact (``schemas/<artifact>.schema.json``)."""
    path = SCHEMA_DIR / f"{artifact}.schema.json"
    return json.loads(path.read_text())


def arrow_schema(artifact: str, include_optional: bool = True) -> pa.Schema:
    doc = load_schema(artifact)
    fields = [
        pa.field(c["name"], _TYPES[c["type"]], nullable=c["nullable"])
        for c in doc["columns"]
        if include_optional or c["required"]
    ]
    meta = {"artifact": artifact, "schema_version": doc["schema_version"], "schema": doc}
    return pa.schema(fields, metadata={METADATA_KEY: json.dumps(meta).encode()})


def _check_version(path: Path, table_schema: pa.Schema, artifact: str) -> dict[str, Any]:
    """The file's ``tagmap`` metadata (empty for files of other tools), checked: JSON, the
    artifact's name, a readable schema version this tagmap reads."""
    meta = table_schema.metadata or {}
    if METADATA_KEY not in meta:
        return {}  # written by another tool: validate columns only
    try:
        info = json.loads(meta[METADATA_KEY])
    except (ValueError, UnicodeDecodeError):
        raise SchemaError(
            f"{path}: its 'tagmap' metadata is not JSON; re-export the file (or drop the metadata)"
        ) from None
    if not isinstance(info, dict):
        raise SchemaError(f"{path}: its 'tagmap' metadata is not a JSON object; re-export the file")
    version = str(info.get("schema_version", "1.0"))
    major = schema_major(version)
    if major is None:
        raise SchemaError(
            f"{path}: 'tagmap' metadata schema_version {version[:40]!r} is not MAJOR.MINOR; re-export the file"
        )
    run = info.get("run_hash")
    if run is not None and not isinstance(run, str):
        raise SchemaError(f"{path}: 'tagmap' metadata run_hash {str(run)[:40]!r} is not text; rebuild the map")
    if major > READ_MAJOR:
        raise SchemaError(
            f"{path}: {info.get('artifact', artifact)} schema version {version} is newer than this "
            f"tagmap {tagmap.__version__} reads (major {READ_MAJOR}); upgrade tagmap to read it"
        )
    if info.get("artifact", artifact) != artifact:
        raise SchemaError(f"{path}: holds a {str(info.get('artifact'))[:40]!r} artifact, expected {artifact!r}")
    return info


def _metadata(artifact: str, run_hash: str | None = None) -> dict[bytes, bytes]:
    """The ``tagmap`` metadata of an artifact's files (with the run hash of a published map)."""
    doc = load_schema(artifact)
    meta: dict[str, Any] = {"artifact": artifact, "schema_version": doc["schema_version"], "schema": doc}
    if run_hash:
        meta["run_hash"] = run_hash
    return {METADATA_KEY: json.dumps(meta).encode()}


def _carried_run_hash(table: pa.Table) -> str | None:
    meta = table.schema.metadata or {}
    try:
        info = json.loads(meta.get(METADATA_KEY, b"{}"))
    except (ValueError, UnicodeDecodeError):
        return None
    value = info.get("run_hash") if isinstance(info, dict) else None
    return value if isinstance(value, str) and value else None


def conform(table: pa.Table, artifact: str, path: Path | str = "<table>", run_hash: str | None = None) -> pa.Table:
    """Cast ``table`` to the artifact's schema: required columns must exist, optional ones are
    filled with their defaults, extra columns are kept after the schema's columns. The run hash
    (``run_hash``, else the one ``table`` carries) stays in the metadata (docs/verify.md)."""
    path = Path(path)
    run_hash = run_hash or _carried_run_hash(table)
    doc = load_schema(artifact)
    n = table.num_rows
    arrays, fields = [], []
    for c in doc["columns"]:
        typ = _TYPES[c["type"]]
        if c["name"] in table.column_names:
            col = table.column(c["name"])
            try:
                if c["type"].startswith("fixed_size_list") and not pa.types.is_fixed_size_list(col.type):
                    col = _to_fixed_list(col, 16, path, c["name"])
                if not col.type.equals(typ):  # a cast (pyarrow.compute, 0.1 s to import) only when needed
                    col = col.cast(typ)
            except (pa.ArrowException, ValueError, TypeError, OverflowError) as exc:
                first = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
                raise SchemaError(
                    f"{path}: column {c['name']!r} has type {col.type}, expected {c['type']}: {first}"
                ) from None
            if not c["nullable"] and col.null_count:
                raise SchemaError(f"{path}: column {c['name']!r} has {col.null_count} null values; it must not")
        elif c["required"]:
            raise SchemaError(
                f"{path}: missing required column {c['name']!r} ({c['type']}); see schemas/{artifact}.schema.json"
            )
        else:
            if c["name"] == "score":
                continue  # optional column without a default: absent stays absent
            default = c.get("default")
            col = pa.array([default] * n, type=typ) if default is not None else pa.nulls(n, type=typ)
            if default is None and c["type"].startswith("float"):
                col = pa.array(np.full(n, np.nan), type=typ)
        arrays.append(col)
        fields.append(pa.field(c["name"], typ, nullable=c["nullable"]))
    known = {c["name"] for c in doc["columns"]}
    for name in table.column_names:
        if name not in known:
            arrays.append(table.column(name))
            fields.append(table.schema.field(name))
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=_metadata(artifact, run_hash)))


def _to_fixed_list(col: pa.ChunkedArray, size: int, path: Path, name: str) -> pa.Array:
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type)):
        raise SchemaError(f"{path}: column {name!r} has type {col.type}, expected a list of {size} numbers per row")
    values = col.to_pylist()
    bad = [i for i, v in enumerate(values) if v is None or len(v) != size]
    if bad:
        raise SchemaError(f"{path}: column {name!r} row {bad[0]} does not hold {size} numbers")
    try:
        flat = np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise SchemaError(
            f"{path}: column {name!r} holds values that are not numbers; write 16 floats per row"
        ) from None
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), size)


def write_table(path: str | os.PathLike, table: pa.Table, artifact: str, run_hash: str | None = None) -> Path:
    """Validate and write one artifact atomically (zstd-compressed Parquet); ``run_hash``: the
    build it is published by (publishing stamps it, docs/verify.md)."""
    path = Path(path)
    table = conform(table, artifact, path, run_hash)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def write_published(src: str | os.PathLike, dst: str | os.PathLike, artifact: str, run_hash: str) -> None:
    """Copy the artifact ``src`` to ``dst`` (not atomically: ``dst`` is the publisher's temporary)
    with ``run_hash`` stamped into its metadata."""
    from tagmap.files import local_path

    table = pq.read_table(local_path(src))
    pq.write_table(conform(table, artifact, Path(src), run_hash), local_path(dst), compression="zstd")


def read_table(path: str | os.PathLike, artifact: str) -> pa.Table:
    """One artifact, checked: a readable Parquet file of this artifact and a schema version this
    tagmap reads, its bytes as the manifest beside it lists them (``integrity``), the columns
    cast to the schema. The run hash it carries stays in the returned table's metadata."""
    from tagmap.files import read_regular

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: not found; a map directory needs {artifact}.parquet")
    data = read_regular(path, f"a map directory needs {artifact}.parquet as a file")
    try:
        parquet = pq.ParquetFile(pa.BufferReader(data))  # one file: no pyarrow.dataset (which imports pandas)
        schema = parquet.schema_arrow
    except (pa.ArrowException, OSError, ValueError, TypeError, IndexError) as exc:
        first = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise InputError(f"{path}: not a readable Parquet file ({first}); re-export it") from None
    info = _check_version(path, schema, artifact)
    integrity.check_file(path, data, info.get("run_hash"))
    try:
        table = parquet.read()
    except (pa.ArrowException, OSError, ValueError, TypeError, IndexError, MemoryError) as exc:
        first = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise InputError(f"{path}: its data cannot be read ({first}); re-export it") from None
    return conform(table, artifact, path, info.get("run_hash"))


# --- viewpoints --------------------------------------------------------------------------------
def viewpoints_to_arrow(vt: ViewpointTable) -> pa.Table:
    n = len(vt)
    cols = {}
    for name in COLUMN_ORDER:
        a = getattr(vt, name)
        if name == "T_world_cam":
            cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(n * 16)), 16)
        elif name == "depth_grid":  # surface grids (schema 1.1), bytes or null
            cols[name] = pa.array(list(a), type=pa.binary())
        elif a.dtype == object:
            cols[name] = pa.array(list(a), type=pa.string())
        else:
            cols[name] = pa.array(a)
    return conform(pa.table(cols), "viewpoints")


_NUMPY_OF_ARROW = {
    pa.float64(): np.float64,
    pa.float32(): np.float32,
    pa.int64(): np.int64,
    pa.int32(): np.int32,
    pa.int16(): np.int16,
    pa.int8(): np.int8,
}


def _to_numpy(col: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """A numeric Arrow column as numpy. pyarrow's ``to_numpy`` imports pandas (about 0.2 s of every
    `tagmap` start, issue 12); fixed-width columns without nulls are read from their buffer instead
    (the same values), booleans through ``to_pylist``, anything else through ``to_numpy``."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    dtype = _NUMPY_OF_ARROW.get(arr.type)
    if dtype is not None and arr.null_count == 0:
        buf = arr.buffers()[1]
        if buf is None:
            return np.zeros(0, dtype=dtype)
        return np.frombuffer(buf, dtype=dtype, count=len(arr), offset=arr.offset * np.dtype(dtype).itemsize)
    if pa.types.is_boolean(arr.type) and arr.null_count == 0:
        return np.array(arr.to_pylist(), dtype=bool)
    return arr.to_numpy(zero_copy_only=False)


_ARROW_OF_NUMPY = {np.dtype(v): k for k, v in _NUMPY_OF_ARROW.items()}


def arrow_array(values: Any) -> pa.Array:
    """A numpy numeric array, or a sequence of str, as an Arrow array built from buffers.

    The same array ``pa.array`` gives (NaN stays NaN, no nulls), without pyarrow's check of
    whether pandas knows the object, which imports pandas (0.15-0.2 s of a `tagmap localize`)."""
    if isinstance(values, np.ndarray) and values.dtype in _ARROW_OF_NUMPY:
        a = np.ascontiguousarray(values)
        return pa.Array.from_buffers(_ARROW_OF_NUMPY[a.dtype], len(a), [None, pa.py_buffer(a)])
    enc = [str(v).encode("utf-8") for v in values]
    offsets = np.zeros(len(enc) + 1, dtype=np.int64)
    np.cumsum([len(e) for e in enc], out=offsets[1:])
    data = pa.py_buffer(b"".join(enc))
    if offsets[-1] < 2**31:
        return pa.StringArray.from_buffers(len(enc), pa.py_buffer(offsets.astype(np.int32)), data)
    return pa.LargeStringArray.from_buffers(len(enc), pa.py_buffer(offsets), data).cast(pa.string())


def viewpoints_from_arrow(table: pa.Table) -> ViewpointTable:
    n = table.num_rows
    kw: dict[str, Any] = {}
    for name in COLUMN_ORDER:
        col = table.column(name)
        if name == "T_world_cam":
            arr = col.combine_chunks()
            # the child values of an unsliced list without nulls: flatten() imports pyarrow.compute
            plain = arr.offset == 0 and arr.null_count == 0
            flat = _to_numpy(arr.values[: 16 * len(arr)] if plain else arr.flatten())
            kw[name] = flat.reshape(n, 4, 4)
        elif name in ("viewpoint_id", "image_path", "filter_reason", "depth_grid"):
            kw[name] = np.array(col.to_pylist(), dtype=object)
        else:
            kw[name] = _to_numpy(col)
    return ViewpointTable(**kw)


def write_viewpoints(path: str | os.PathLike, vt: ViewpointTable) -> Path:
    return write_table(path, viewpoints_to_arrow(vt), "viewpoints")


def read_viewpoints(path: str | os.PathLike) -> ViewpointTable:
    """The viewpoints of ``path``, values checked (``artifact_checks``); ``run_hash``: the
    build that published the file, if any."""
    from tagmap.mapdir.artifact_checks import check_viewpoints

    table = read_table(path, "viewpoints")
    try:
        vt = viewpoints_from_arrow(table)
    except (ValueError, TypeError) as exc:
        raise SchemaError(f"{path}: {exc}") from None
    check_viewpoints(vt, path)
    vt.run_hash = _carried_run_hash(table)  # type: ignore[attr-defined]
    return vt


# --- tags ----------------------------------------------------------------------------------------
def tags_to_arrow(tm: TagMap) -> pa.Table:
    tags, vids, conf = tm.pairs()
    conf_arr = pa.array(conf, type=pa.float32(), mask=np.isnan(conf))
    return conform(
        pa.table(
            {
                "tag": pa.array(tags, pa.string()),
                "viewpoint_id": pa.array(list(vids), pa.string()),
                "confidence": conf_arr,
                "source": pa.array(tm.sources(), pa.string()),  # schema 1.1: null = the tagger
            }
        ),
        "tags",
    )


def write_tags(path: str | os.PathLike, tm: TagMap) -> Path:
    return write_table(path, tags_to_arrow(tm), "tags")


def tagmap_from_tables(vt: ViewpointTable, tags: pa.Table, path: Path | str = TAGS_FILE) -> TagMap:
    vids = tags.column("viewpoint_id").to_pylist()
    unknown = sorted({v for v in vids if v not in vt})
    if unknown:
        raise SchemaError(
            f"{path}: viewpoint_id {unknown[0]!r} (and {len(unknown) - 1} more) not in viewpoints.parquet"
        )
    conf = tags.column("confidence").to_pylist()
    source = tags.column("source").to_pylist() if "source" in tags.column_names else None
    tm = TagMap(vt, tags.column("tag").to_pylist(), vids, conf, source)
    tm.run_hash = _carried_run_hash(tags) or getattr(vt, "run_hash", None)
    return tm


# --- proposals and pose graph -----------------------------------------------------------------------
def write_proposals(path: str | os.PathLike, table: pa.Table) -> Path:
    return write_table(path, table, "proposals")


def read_proposals(path: str | os.PathLike) -> pa.Table:
    from tagmap.mapdir.artifact_checks import check_proposals

    table = read_table(path, "proposals")
    check_proposals(table, path)
    return table


def write_pose_graph(map_dir: str | os.PathLike, nodes: pa.Table, edges: pa.Table) -> None:
    d = Path(map_dir)
    write_table(d / POSE_GRAPH_NODES_FILE, nodes, "pose_graph_nodes")
    write_table(d / POSE_GRAPH_EDGES_FILE, edges, "pose_graph_edges")


def read_pose_graph(map_dir: str | os.PathLike) -> tuple[pa.Table, pa.Table] | None:
    d = Path(map_dir)
    n, e = d / POSE_GRAPH_NODES_FILE, d / POSE_GRAPH_EDGES_FILE
    if not n.exists():
        return None
    if not e.exists():
        raise InputError(f"{e}: missing; a pose graph needs both {n.name} and {e.name}")
    from tagmap.mapdir.artifact_checks import check_pose_graph

    def read() -> tuple[pa.Table, pa.Table]:
        nodes, edges = read_table(n, "pose_graph_nodes"), read_table(e, "pose_graph_edges")
        integrity.check_one_run(d, integrity.stamped((n.name, e.name), (nodes, edges)))
        check_pose_graph(nodes, edges, d)
        return nodes, edges

    return integrity.consistent(d, read)


# --- manifest ----------------------------------------------------------------------------------------
def build_manifest(**sections: Any) -> dict:
    """A manifest with the fixed sections filled in; ``sections`` add or override keys."""
    manifest = {
        "schema_version": load_schema("manifest")["schema_version"],
        "tagmap_version": tagmap.__version__,
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "conventions": dict(CONVENTIONS),
        "units": dict(UNITS),
        "artifacts": {
            name: {"artifact": name.split(".")[0], "schema_version": load_schema(name.split(".")[0])["schema_version"]}
            for name in (VIEWPOINTS_FILE, TAGS_FILE, PROPOSALS_FILE, POSE_GRAPH_NODES_FILE, POSE_GRAPH_EDGES_FILE)
        },
    }
    for key, value in sections.items():
        if isinstance(value, Mapping) and isinstance(manifest.get(key), dict):
            manifest[key] = {**manifest[key], **value}
        else:
            manifest[key] = value
    return manifest


def write_manifest(path: str | os.PathLike, manifest: Mapping) -> Path:
    write_text_atomic(path, json.dumps(manifest, indent=2, sort_keys=False, default=json_default) + "\n")
    return Path(path)


# --- whole map directories -------------------------------------------------------------------------------
def save_map(map_dir: str | os.PathLike, tm: TagMap, manifest: Mapping | None = None) -> Path:
    """Write ``viewpoints.parquet``, ``tags.parquet`` and (when given) ``manifest.json``, last,
    listing the two files' sha256 and size (``files``), so loaders can check the map as a unit
    (``integrity``). The files carry no run hash: that is the pipeline's (``publish``)."""
    d = Path(map_dir)
    d.mkdir(parents=True, exist_ok=True)
    write_viewpoints(d / VIEWPOINTS_FILE, tm.viewpoints)
    write_tags(d / TAGS_FILE, tm)
    if manifest is None:  # a manifest already there lists the new files (else it would refuse them)
        manifest = read_manifest(d / MANIFEST_FILE)
    if manifest is not None:
        doc = {k: v for k, v in dict(manifest).items() if k != "run_hash"}
        files = {k: v for k, v in dict(doc.get("files") or {}).items() if (d / k).is_file()}
        files.update({name: integrity.file_entry(d / name) for name in (VIEWPOINTS_FILE, TAGS_FILE)})
        doc["files"] = files
        write_manifest(d / MANIFEST_FILE, doc)
    return d


def load_map(map_dir: str | os.PathLike) -> TagMap:
    """Load the tag map of a map directory (viewpoints + tags), checked as one published map
    (``integrity``: file hashes against the manifest, one run hash, valid values); a map
    without a manifest (another tool's) loads with a warning."""
    d = Path(map_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a map directory; build one with `luigi --module pipeline BuildTagMap`")
    return integrity.consistent(d, lambda: _load_map(d))


def read_tag_map(viewpoints_path: str | os.PathLike, tags_path: str | os.PathLike) -> TagMap:
    """A tag map from two files anywhere (a stage folder's), values checked; no map-level checks."""
    from tagmap.mapdir.artifact_checks import check_tags

    vt = read_viewpoints(viewpoints_path)
    tags = read_table(tags_path, "tags")
    check_tags(tags, tags_path)
    return tagmap_from_tables(vt, tags, Path(tags_path))


def _load_map(d: Path) -> TagMap:
    from tagmap.mapdir.artifact_checks import check_tags

    vt = read_viewpoints(d / VIEWPOINTS_FILE)
    tags = read_table(d / TAGS_FILE, "tags")
    integrity.check_one_run(d, {VIEWPOINTS_FILE: getattr(vt, "run_hash", None), TAGS_FILE: _carried_run_hash(tags)})
    check_tags(tags, d / TAGS_FILE)
    return tagmap_from_tables(vt, tags, d / TAGS_FILE)


def disk_bytes(map_dir: str | os.PathLike, names: tuple[str, ...] = (VIEWPOINTS_FILE, TAGS_FILE)) -> dict[str, int]:
    d = Path(map_dir)
    sizes = {n: (d / n).stat().st_size for n in names if (d / n).exists()}
    sizes["total"] = sum(sizes.values())
    return sizes
