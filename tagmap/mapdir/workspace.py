"""The map directory OUT of a build: its names (the one place the final names live), ownership,
stage folders, and the build log and status. Publishing is ``publish``, the lock ``buildlock``.

- **Ownership** (:func:`owns_out_dir`, :func:`claim_out_dir`): OUT records which scene it belongs
  to (``tagmap-scene.json``) and refuses another scene; a folder without that record is ours
  only when it holds nothing but this pipeline's bookkeeping.
- **Stage folders** (:func:`building_stage_dir`, used by ``tagmap.stages.runner.run_stage``):
  a stage writes into a hidden temporary folder and renames it to ``OUT/stages/<stage>-<hash>/``
  when complete, after writing ``stage.json`` last: a folder under its final name is complete.
  Temporary folders of dead processes are removed by the next run.
- **Build log and status**: ``build-log.jsonl`` (one JSON line per stage start / note / finish,
  with host and pid) and ``build-status.json`` (ok or failed with the message, and the run hash).
- **The build lock** (``buildlock``, ``OUT/build.lock``): a second build of a running OUT
  fails naming ``pid@host``; luigid workers of the same build share it.
- **Publishing** (``publish.publish_map``): the final artifacts under their fixed
  names, the run hash stamped into every Parquet file, then ``manifest.json`` (written last, with
  every file's sha256 and size, every stage's options, the tagger, the inputs, scale and world
  up), then the status; superseded stage folders are pruned (docs/verify.md).

The Luigi tasks (``pipeline``) and the plain driver (``tagmap.driver``) both go through these
functions, so both build the same folders. Nothing here imports the stages: a stage folder is
told by its name and ``stage.json`` (:func:`is_stage_entry`).
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import re
import shutil
import socket
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.mapdir.atomic import (
    json_default,
    parse_temporary,
    remove_aside,
    remove_temporaries,
    temporary_path,
    write_json_atomic,
    write_text_atomic,
)
from tagmap.mapdir.buildlock import LOCK_FILE
from tagmap.mapdir.hashing import HASH_LENGTH

STAGES_DIR = "stages"
STAGE_RECORD = "stage.json"
SCENE_RECORD = "tagmap-scene.json"
BUILD_LOG = "build-log.jsonl"
BUILD_STATUS = "build-status.json"
MANIFEST_FILE = "manifest.json"
BOOKKEEPING = (SCENE_RECORD, BUILD_LOG, BUILD_STATUS, STAGES_DIR, LOCK_FILE)
CACHE_DIR = "cache"  # tagmap.grounding.paths.CACHE_DIR: per-map caches of tagmap ask / chat / mcp
CACHE_FILES = ("tag_embeddings-*.npy",)  # what tagmap writes there (tagmap.grounding.resolver)

STAGE_FOLDER = re.compile(rf"[a-z][a-z0-9_]*-[0-9a-f]{{{HASH_LENGTH}}}")  # <stage>-<hash> under stages/

# final name in OUT -> (stage, attribute of that stage's Outputs)
FINAL_FILES: dict[str, tuple[str, str]] = {
    "viewpoints.parquet": ("export", "viewpoints_parquet"),
    "tags.parquet": ("export", "tags_parquet"),
    "proposals.parquet": ("proposals", "proposals_parquet"),
    "pose_graph_nodes.parquet": ("pose_graph", "nodes_parquet"),
    "pose_graph_edges.parquet": ("pose_graph", "edges_parquet"),
    "mesh.ply": ("mesh", "mesh_ply"),
}
# final folder in OUT -> (stage, attribute); published when it exists, else removed from OUT
FINAL_DIRS: dict[str, tuple[str, str]] = {"sparse": ("poses", "sparse_dir")}


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# --- ownership -------------------------------------------------------------------------------------
def _read_scene_record(out: Path) -> dict[str, Any] | None:
    path = out / SCENE_RECORD
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        raise InputError(f"{path}: unreadable scene record; delete {out} or choose another --out-dir") from None


def owns_out_dir(out_dir: str | os.PathLike, scene_dir: str | os.PathLike, fingerprint: str | None = None) -> bool:
    """True when OUT is this scene's: its record names this scene folder or (a moved folder, or
    the same folder with changed files) this input fingerprint; or it has no record and holds
    nothing but this pipeline's bookkeeping (a first build that failed early). Never write into
    someone else's folder."""
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        return False  # a file (or a FIFO ...) named as OUT: never ours to write into
    try:
        record = _read_scene_record(out)
    except InputError:
        return False
    if record is None:
        # only the bookkeeping of a first build that failed early (and its temporaries): hidden
        # files of other programs (.git, .DS_Store, a user's .notes.tmp) make OUT not ours
        return not out.exists() or all(p.name in BOOKKEEPING or _is_our_temporary(p.name) for p in out.iterdir())
    same_folder = record.get("scene_dir") == str(Path(scene_dir).resolve())
    return same_folder or (fingerprint is not None and record.get("fingerprint") == fingerprint)


def foreign_entries(out_dir: str | os.PathLike, limit: int = 1) -> list[Path]:
    """Up to ``limit`` entries of OUT this pipeline did not make; none: OUT holds only its own files.

    The one predicate of "only this pipeline's own files" (OUT reuse, ``tagmap clean``): the
    bookkeeping (``BOOKKEEPING``), the published map's files (``FINAL_FILES``, ``FINAL_DIRS``,
    ``manifest.json``), the pipeline's temporaries of those names, under ``stages/`` only stage
    folders (``<stage>-<hash>`` with their ``stage.json``, ``.partial`` work) and temporaries, and
    under ``cache/`` only tagmap's embedding caches (``CACHE_FILES``). Anything else (a user's
    notes, ``.git``, ``transcripts/``, an evaluation report) is foreign.
    """
    out = Path(out_dir)
    found: list[Path] = []
    if not out.is_dir():
        return found
    top = {*BOOKKEEPING, *FINAL_FILES, *FINAL_DIRS, MANIFEST_FILE, CACHE_DIR}
    for p in sorted(out.iterdir()):
        ours = (p.name in top or _is_our_temporary(p.name)) and not (p.name == STAGES_DIR and not p.is_dir())
        if ours and p.name == STAGES_DIR:
            found += [q for q in sorted(p.iterdir()) if not is_stage_entry(q)]
        elif ours and p.name == CACHE_DIR:
            found += [q for q in (sorted(p.iterdir()) if p.is_dir() else [p]) if not is_cache_entry(q)]
        elif not ours:
            found.append(p)
        if len(found) >= limit:
            break
    return found[:limit]


def is_stage_entry(path: Path) -> bool:
    """An entry of ``OUT/stages/`` this pipeline made: a stage folder ``<stage>-<hash>`` with its
    ``stage.json``, its ``.partial`` work folder, or one of the pipeline's temporaries. Told by the
    folder's name and record, not by the list of today's stages (which lives above this package),
    so the folder of a stage an older tagmap had is still the pipeline's."""
    if parse_temporary(path.name) is not None:
        return True
    partial = path.name.endswith(".partial")
    name = path.name[: -len(".partial")] if partial else path.name
    if not STAGE_FOLDER.fullmatch(name) or not path.is_dir() or path.is_symlink():
        return False
    return partial or (path / STAGE_RECORD).is_file()


def is_cache_entry(path: Path) -> bool:
    """A file of ``OUT/cache/`` tagmap wrote (``CACHE_FILES``, or a temporary of one)."""
    parsed = parse_temporary(path.name)
    name = parsed[0] if parsed is not None else path.name
    return path.is_file() and not path.is_symlink() and any(fnmatch.fnmatch(name, pat) for pat in CACHE_FILES)


def reusable_failed_out(out_dir: str | os.PathLike) -> bool:
    """OUT holds no published map (no ``manifest.json``) and only this pipeline's own files: a
    failed build's, of any scene, which the next build reuses (its stage folders removed)."""
    out = Path(out_dir)
    return out.is_dir() and not (out / MANIFEST_FILE).exists() and not foreign_entries(out)


def clear_stage_folders(out_dir: str | os.PathLike) -> list[Path]:
    """Remove OUT's stage folders (each renamed to a temporary first, so a kill never leaves a
    folder that looks complete with files missing); temporaries of live processes are kept."""
    from tagmap.mapdir.atomic import is_stale_temporary

    stages = Path(out_dir) / STAGES_DIR
    removed = []
    for p in sorted(stages.iterdir()) if stages.is_dir() else ():
        if parse_temporary(p.name) is not None and not is_stale_temporary(p.name):
            continue  # a live process's
        if remove_aside(p):
            removed.append(p)
    return removed


def claim_out_dir(out_dir: str | os.PathLike, scene_dir: str | os.PathLike, fingerprint: Mapping[str, Any]) -> Path:
    """Record in OUT which scene it belongs to, or refuse (one line) when it belongs to another.

    An OUT of another scene that holds no published map and only this pipeline's own files (a
    failed build) is taken over: its stage folders are removed, nothing else is touched."""
    out = Path(out_dir).resolve()
    scene = str(Path(scene_dir).resolve())
    sha = fingerprint.get("sha256")
    record = _read_scene_record(out)
    if not owns_out_dir(out, scene, sha):
        if reusable_failed_out(out):
            removed = clear_stage_folders(out)
            before = (record or {}).get("scene_dir")
            append_build_log(
                out,
                "build",
                "",
                "note",
                message=f"reused the out directory of a build that did not finish ({before}): "
                f"{len(removed)} stage folders removed",
            )
        elif record is not None and (out / MANIFEST_FILE).exists():
            raise InputError(
                f"{out}: this out directory holds the published map of another scene ({record.get('scene_dir')}); "
                f"choose another --out-dir for {scene}, or delete {out} to replace that map"
            )
        else:
            what = foreign_entries(out)
            named = f" ({what[0].relative_to(out)} is not its)" if what else ""
            raise InputError(
                f"{out}: out directory is not empty and was not made by this pipeline{named}; "
                "choose an empty or new --out-dir"
            )
    path = out / SCENE_RECORD
    if record is None or record.get("scene_dir") != scene or record.get("fingerprint") != sha:
        write_json_atomic(path, {"scene_dir": scene, "fingerprint": sha, "claimed_utc": _utc_now()})
    return path


def _is_our_temporary(name: str) -> bool:
    parsed = parse_temporary(name)
    return parsed is not None and parsed[0] in (*BOOKKEEPING, *FINAL_FILES, *FINAL_DIRS, MANIFEST_FILE)


def check_writable_out_dir(out_dir: str | os.PathLike) -> Path:
    """OUT is a folder this process can write (or can be made): else one line naming the fix."""
    out = Path(out_dir).absolute()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file, not a folder; pass a folder (new or made by this pipeline) as --out-dir")
    probe = out
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{out}: {probe} is a file, not a folder; pass another --out-dir")
    if not os.access(probe, os.W_OK | os.X_OK):
        what = "out directory" if probe == out else f"folder {probe}"
        raise InputError(f"{out}: the {what} is read-only; make it writable or pass another --out-dir")
    return out


def prepare_out_dir(
    out_dir: str | os.PathLike, scene_dir: str | os.PathLike, run: str | None = None, owner: Any = None
) -> None:
    """Before the first stage: OUT writable, ours (or new, or a failed build's of any scene:
    ``reusable_failed_out``), this build registered in its lock (``run``: the build's identity;
    another running build is refused), the scene claimed (a failed build's stage folders removed),
    dead runs' temporaries cleared."""
    from tagmap.mapdir import buildlock
    from tagmap.mapdir.hashing import fingerprint_inputs

    out = check_writable_out_dir(out_dir)
    fingerprint = fingerprint_inputs(scene_dir)
    if not owns_out_dir(out, scene_dir, fingerprint.get("sha256")) and not reusable_failed_out(out):
        claim_out_dir(out, scene_dir, fingerprint)  # raises the one-line refusal
    if run is not None:
        buildlock.acquire(out, run, owner)
    claim_out_dir(out, scene_dir, fingerprint)
    remove_temporaries(out / STAGES_DIR)  # dead runs' temporaries (other processes' stay)


# --- stage folders ---------------------------------------------------------------------------------
def stage_dir(out_dir: str | os.PathLike, stage: str, stage_hash: str) -> Path:
    """A stage's folder, absolute: paths recorded inside stage outputs (undistorted images under
    OUT) must not depend on the working folder, nor be read against the scene folder."""
    return Path(out_dir).absolute() / STAGES_DIR / f"{stage}-{stage_hash}"


def stage_complete(path: str | os.PathLike) -> bool:
    return (Path(path) / STAGE_RECORD).is_file()


@contextlib.contextmanager
def building_stage_dir(final: str | os.PathLike, record: Mapping[str, Any] | None = None) -> Iterator[Path]:
    """Yield a hidden temporary folder beside ``final``; rename it to ``final`` on success.

    ``stage.json`` (``record``: the stage's options and hashes) is written last inside it, then
    the folder is renamed, so a folder under its final name is always complete. On error the
    temporary folder is removed.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(final)
    tmp.mkdir()
    try:
        yield tmp
        write_text_atomic(
            tmp / STAGE_RECORD,
            json.dumps({**(record or {}), "finished_utc": _utc_now()}, indent=1, default=json_default) + "\n",
        )
        remove_temporaries(tmp, live=True)
        try:
            os.rename(tmp, final)
        except OSError:
            if stage_complete(final):  # another worker finished the same stage first
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def partial_dir(out_dir: str | os.PathLike, stage: str, stage_hash: str) -> Path:
    final = stage_dir(out_dir, stage, stage_hash)
    return final.parent / f"{final.name}.partial"


# --- build log and status -------------------------------------------------------------------------
def append_build_log(out_dir: str | os.PathLike, stage: str, stage_hash: str, event: str, **info: Any) -> None:
    """Append one JSON line to OUT/build-log.jsonl (which stage ran, where, when)."""
    from tagmap.mapdir.hashing import canonical_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entry = {
        "stage": stage,
        "hash": stage_hash,
        "event": event,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "utc": _utc_now(),
        **info,
    }
    line = canonical_json(entry) + "\n"
    fd = os.open(out / BUILD_LOG, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def read_build_log(out_dir: str | os.PathLike) -> list[dict]:
    p = Path(out_dir) / BUILD_LOG
    if not p.exists():
        return []
    entries = []
    for line in p.read_text(errors="replace").splitlines():
        try:
            entry = json.loads(line) if line.strip() else None
        except ValueError:  # a line torn by a full disk or an editor: skipped
            continue
        if isinstance(entry, dict):
            entries.append(entry)
    return entries


def write_build_status(
    out_dir: str | os.PathLike, status: str, run_hash: str | None, message: str = "", scene_dir: str | None = None
) -> None:
    write_json_atomic(
        Path(out_dir) / BUILD_STATUS,
        {"status": status, "run_hash": run_hash, "message": message, "scene_dir": scene_dir, "utc": _utc_now()},
    )


def read_build_status(out_dir: str | os.PathLike) -> dict | None:
    p = Path(out_dir) / BUILD_STATUS
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


def record_failure(out_dir: str | os.PathLike, scene_dir: str | os.PathLike, exception: BaseException) -> None:
    """``build-status.json`` = failed with the message, in an OUT this scene owns (else nothing)."""
    if not owns_out_dir(out_dir, scene_dir):
        return
    with contextlib.suppress(OSError):
        message = f"{type(exception).__name__}: {exception}"
        write_build_status(out_dir, "failed", None, message, str(Path(scene_dir).resolve()))


def leftover_temporaries(out_dir: str | os.PathLike) -> list[Path]:
    """Temporary files or folders under OUT (none should remain after a successful build)."""
    found = []
    for p in Path(out_dir).rglob("*"):
        n = p.name
        if (n.startswith(".") and (".tmp" in n or ".old-" in n)) or n.endswith(".partial") or "-luigi-tmp-" in n:
            found.append(p)
    return found
