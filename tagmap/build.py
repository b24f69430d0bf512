"""Stage-level glue of the batch pipeline: what each stage does, without Luigi.

The Luigi tasks in ``tasks/`` only wire parameters and targets to the functions here, so every
stage can be run and tested from plain Python. The pieces:

- **Config hashes** (``config_hash``): a stage's directory ``OUT/stages/<stage>-<hash>/`` is named
  by a hash of the stage's own parameters AND the hashes of the stages it reads, so a changed
  parameter gives new directories for exactly the affected stages and never reuses a stale one.
- **Stage directories** (``building_stage_dir``): a stage writes into a hidden temporary folder
  and renames it to its final name when complete; a folder under its final name is complete.
- **Input fingerprints** (``fingerprint_inputs``) and **out-directory ownership**
  (``claim_out_dir``): OUT records which scene it belongs to and refuses another scene.
- **Stages**: ``run_ingest``, ``run_poses``, ``run_mesh``, ``run_depth_filter``, ``run_tagging``
  (fixed batches, one chunk file per batch written atomically, resumed after a kill),
  ``run_export``, ``run_pose_graph``, ``run_proposals``; each writes its stage folder.
- **Publishing** (``publish``): the final artifacts with fixed names in OUT, each replaced
  atomically, and ``manifest.json`` with every parameter of every stage, the tagger, the input
  fingerprints, the scale source and the world up axis (``build_run_manifest``).

Progress goes to a ``progress(done, total, message)`` callback (the tasks forward it to the
central scheduler) and to tqdm on stderr.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import shutil
import socket
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from tagmap.atomic import atomic_path, remove_stale_temporaries, write_text_atomic
from tagmap.errors import InputError, TagmapError

Progress = Callable[[int, int, str], None]

STAGES = ("ingest", "poses", "mesh", "depth", "tagging", "export", "pose_graph", "proposals")
STAGES_DIR = "stages"
STAGE_RECORD = "stage.json"
SCENE_RECORD = "tagmap-scene.json"
BUILD_LOG = "build-log.jsonl"
BUILD_STATUS = "build-status.json"
PUBLISHED_RECORD = ".published.json"
HASH_LENGTH = 12


# --------------------------------------------------------------------------------------------
# hashing and fingerprints
# --------------------------------------------------------------------------------------------
def canonical_json(value: Any) -> str:
    """Deterministic JSON (sorted keys, no whitespace) of parameters, for hashing."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_json_default)


def config_hash(stage: str, params: Mapping[str, Any], upstream: Mapping[str, str] | None = None) -> str:
    """Hash of a stage's own parameters and its upstream stages' hashes (12 hex digits).

    Including the upstream hashes chains the stages: changing a parameter of stage k changes
    the hash of k and of every stage that reads k's output, and no other.
    """
    doc = {"stage": stage, "params": dict(params), "upstream": dict(upstream or {})}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()[:HASH_LENGTH]


def _listing(scene_dir: Path) -> list[tuple[str, int, int]]:
    files = []
    for root, dirs, names in os.walk(scene_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(names):
            if name.startswith("."):
                continue
            p = Path(root) / name
            st = p.stat()
            files.append((p.relative_to(scene_dir).as_posix(), st.st_size, st.st_mtime_ns))
    return files


@functools.lru_cache(maxsize=64)
def _fingerprint_cached(scene_dir: str, listing: tuple[tuple[str, int, int], ...]) -> dict:
    h = hashlib.sha256()
    total = 0
    for rel, size, _mtime in listing:
        h.update(rel.encode() + b"\0" + str(size).encode() + b"\0")
        with open(Path(scene_dir) / rel, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        total += size
    return {"sha256": h.hexdigest(), "n_files": len(listing), "n_bytes": total,
            "method": "sha256 over relative file names, sizes and contents (hidden files excluded)"}


def fingerprint_inputs(scene_dir: str | os.PathLike) -> dict:
    """sha256 over the names, sizes and contents of every (non-hidden) file of the scene folder.

    Cached per process on (path, names, sizes, mtimes), so scheduling many tasks of one scene
    hashes it once.
    """
    d = Path(scene_dir).resolve()
    if not d.exists():
        raise InputError(f"{d}: scene folder not found; pass an existing folder as --scene-dir")
    if not d.is_dir():
        raise InputError(f"{d}: is a file, not a scene folder; pass the folder that holds the images as --scene-dir")
    listing = tuple(_listing(d))
    if not listing:
        raise InputError(f"{d}: scene folder is empty; put the images (and depth/poses) in it or pass another --scene-dir")
    return dict(_fingerprint_cached(str(d), listing))


def claim_out_dir(out_dir: str | os.PathLike, scene_dir: str | os.PathLike, fingerprint: Mapping[str, Any]) -> Path:
    """Record in OUT which scene it belongs to, or refuse when it belongs to another.

    OUT is the same scene's when its record names the same scene folder or the same input
    fingerprint (a moved folder, or the same folder with changed files, is still the same
    scene); a non-empty OUT without a record was not made by this pipeline and is refused too.
    """
    out = Path(out_dir).resolve()
    scene = str(Path(scene_dir).resolve())
    record_path = out / SCENE_RECORD
    if record_path.exists():
        try:
            record = json.loads(record_path.read_text())
        except json.JSONDecodeError:
            raise InputError(f"{record_path}: unreadable scene record; delete {out} or choose another --out-dir") from None
        if record.get("scene_dir") != scene and record.get("fingerprint") != fingerprint.get("sha256"):
            raise InputError(
                f"{out}: this out directory belongs to another scene ({record.get('scene_dir')}); "
                f"choose another --out-dir for {scene} or delete {out}"
            )
        if record.get("scene_dir") == scene and record.get("fingerprint") == fingerprint.get("sha256"):
            return record_path
    elif out.exists() and any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise InputError(
            f"{out}: out directory is not empty and was not made by this pipeline; choose an empty or new --out-dir"
        )
    write_text_atomic(record_path, json.dumps({"scene_dir": scene, "fingerprint": fingerprint.get("sha256"),
                                               "claimed_utc": _utc_now()}, indent=1) + "\n")
    return record_path


# --------------------------------------------------------------------------------------------
# stage directories
# --------------------------------------------------------------------------------------------
def stage_dir(out_dir: str | os.PathLike, stage: str, stage_hash: str) -> Path:
    return Path(out_dir) / STAGES_DIR / f"{stage}-{stage_hash}"


def _host_pid_tag() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


@contextlib.contextmanager
def building_stage_dir(final: str | os.PathLike, record: Mapping[str, Any] | None = None) -> Iterator[Path]:
    """Yield a hidden temporary folder beside ``final``; rename it to ``final`` on success.

    ``stage.json`` (the stage's parameters and hashes) is written last inside it, then the
    folder is renamed, so a folder under its final name is always complete. On error the
    temporary folder is removed.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{_host_pid_tag()}-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    try:
        yield tmp
        write_text_atomic(tmp / STAGE_RECORD, json.dumps({**(record or {}), "finished_utc": _utc_now()},
                                                         indent=1, default=_json_default) + "\n")
        remove_stale_temporaries(tmp)
        try:
            os.rename(tmp, final)
        except OSError:
            if (final / STAGE_RECORD).exists():  # another worker finished the same stage first
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def stage_complete(path: str | os.PathLike) -> bool:
    return (Path(path) / STAGE_RECORD).is_file()


def remove_stale_stage_temporaries(out_dir: str | os.PathLike) -> list[Path]:
    """Remove temporary stage folders of dead processes on this host (left by a kill)."""
    removed: list[Path] = []
    stages = Path(out_dir) / STAGES_DIR
    if not stages.is_dir():
        return removed
    host = socket.gethostname()
    for p in stages.iterdir():
        if not (p.name.startswith(".") and ".tmp-" in p.name):
            continue
        tag = p.name.rsplit(".tmp-", 1)[1]
        parts = tag.rsplit("-", 2)
        if len(parts) == 3 and parts[0] == host and parts[1].isdigit() and _pid_alive(int(parts[1])):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def append_build_log(out_dir: str | os.PathLike, stage: str, stage_hash: str, event: str, **info: Any) -> None:
    """Append one JSON line to OUT/build-log.jsonl (which stage ran, where, when)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    line = canonical_json({"stage": stage, "hash": stage_hash, "event": event, "host": socket.gethostname(),
                           "pid": os.getpid(), "utc": _utc_now(), **info}) + "\n"
    fd = os.open(out / BUILD_LOG, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def read_build_log(out_dir: str | os.PathLike) -> list[dict]:
    p = Path(out_dir) / BUILD_LOG
    if not p.exists():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def read_json(path: str | os.PathLike) -> dict:
    return json.loads(Path(path).read_text())


def write_json(path: str | os.PathLike, value: Any) -> None:
    write_text_atomic(path, json.dumps(value, indent=1, default=_json_default) + "\n")


# --------------------------------------------------------------------------------------------
# tagging in fixed batches, resumable
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TagItem:
    """One viewpoint to tag: its id, its RGB image and (labels tagger) its instance-id image."""

    viewpoint_id: str
    image_path: str
    labels_path: str | None = None


TagRow = tuple[str, str, float | None]  # (tag, viewpoint_id, confidence)


def chunk_name(index: int) -> str:
    return f"chunk-{index:05d}.json"


def tag_in_chunks(
    items: Sequence[TagItem],
    tag_batch: Callable[[Sequence[Any]], list[list[tuple[str, float]]]],
    load_input: Callable[[TagItem], Any],
    chunk_dir: str | os.PathLike,
    batch_size: int,
    progress: Progress | None = None,
) -> list[TagRow]:
    """Tag ``items`` in fixed batches of ``batch_size``; one chunk file per batch.

    Batch k always holds items[k*B:(k+1)*B], so an interrupted run resumes exactly: a chunk file
    whose frame list matches is reused, every other batch is tagged and its chunk written
    atomically. Returns all (tag, viewpoint_id, confidence) rows in item order.
    """
    if batch_size < 1:
        raise InputError(f"batch size {batch_size}: must be at least 1; pass --batch-size 1 or more")
    chunk_dir = Path(chunk_dir)
    chunk_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(chunk_dir)
    n_batches = math.ceil(len(items) / batch_size)
    rows: list[TagRow] = []
    from tqdm import tqdm

    bar = tqdm(total=len(items), desc="tagging", unit="img", file=sys.stderr, leave=False,
               disable=None if sys.stderr.isatty() else False, mininterval=1.0)
    try:
        for k in range(n_batches):
            batch = list(items[k * batch_size:(k + 1) * batch_size])
            ids = [it.viewpoint_id for it in batch]
            path = chunk_dir / chunk_name(k)
            doc = _read_chunk(path, ids)
            if doc is None:
                outputs = tag_batch([load_input(it) for it in batch])
                if len(outputs) != len(batch):
                    raise TagmapError(f"tagger returned {len(outputs)} results for a batch of {len(batch)} images")
                doc = {"viewpoint_ids": ids,
                       "tags": [[[str(t), None if c is None or not np.isfinite(c) else float(c)] for t, c in out]
                                for out in outputs]}
                write_text_atomic(path, json.dumps(doc) + "\n")
            for vid, tags in zip(doc["viewpoint_ids"], doc["tags"]):
                rows.extend((t, vid, c) for t, c in tags)
            bar.update(len(batch))
            if progress is not None:
                progress(min((k + 1) * batch_size, len(items)), len(items), f"tagged batch {k + 1}/{n_batches}")
    finally:
        bar.close()
    return rows


def _read_chunk(path: Path, ids: list[str]) -> dict | None:
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return doc if doc.get("viewpoint_ids") == ids else None


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
