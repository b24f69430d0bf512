"""The map directory OUT of a build: ownership, stage folders, the build log and status, and
publishing the final artifacts under their fixed names (the one place those names live).

- **Ownership** (:func:`owns_out_dir`, :func:`claim_out_dir`): OUT records which scene it belongs
  to (``tagmap-scene.json``) and refuses another scene; a folder without that record is ours
  only when it holds nothing but this pipeline's bookkeeping.
- **Stage folders** (:func:`run_stage`, :func:`building_stage_dir`): a stage writes into a hidden
  temporary folder and renames it to ``OUT/stages/<stage>-<hash>/`` when complete, after writing
  ``stage.json`` last: a folder under its final name is complete. Temporary folders of dead
  processes are removed by the next run.
- **Build log and status**: ``build-log.jsonl`` (one JSON line per stage start / note / finish,
  with host and pid) and ``build-status.json`` (ok or failed with the message, and the run hash).
- **Publishing** (:func:`publish_map`): the final artifacts copied to their fixed names in OUT,
  each atomically, then ``manifest.json`` (every stage's options, the tagger, the inputs, scale
  and world up), then the status.

The Luigi tasks (``pipeline``) and the plain driver (``tagmap.driver``) both go through these
functions, so both build the same folders.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from tagmap.atomic import (
    atomic_path,
    json_default,
    remove_stale_temporaries,
    replace_dir,
    write_json_atomic,
    write_text_atomic,
)
from tagmap.errors import InputError

STAGES_DIR = "stages"
STAGE_RECORD = "stage.json"
SCENE_RECORD = "tagmap-scene.json"
BUILD_LOG = "build-log.jsonl"
BUILD_STATUS = "build-status.json"
MANIFEST_FILE = "manifest.json"
BOOKKEEPING = (SCENE_RECORD, BUILD_LOG, BUILD_STATUS, STAGES_DIR)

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


def _host_pid_tag() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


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
    try:
        record = _read_scene_record(out)
    except InputError:
        return False
    if record is None:
        return not out.exists() or all(p.name in BOOKKEEPING or p.name.startswith(".") for p in out.iterdir())
    same_folder = record.get("scene_dir") == str(Path(scene_dir).resolve())
    return same_folder or (fingerprint is not None and record.get("fingerprint") == fingerprint)


def claim_out_dir(out_dir: str | os.PathLike, scene_dir: str | os.PathLike, fingerprint: Mapping[str, Any]) -> Path:
    """Record in OUT which scene it belongs to, or refuse (one line) when it belongs to another."""
    out = Path(out_dir).resolve()
    scene = str(Path(scene_dir).resolve())
    sha = fingerprint.get("sha256")
    record = _read_scene_record(out)
    if not owns_out_dir(out, scene, sha):
        if record is not None:
            raise InputError(
                f"{out}: this out directory belongs to another scene ({record.get('scene_dir')}); "
                f"choose another --out-dir for {scene} or delete {out}"
            )
        raise InputError(
            f"{out}: out directory is not empty and was not made by this pipeline; choose an empty or new --out-dir"
        )
    path = out / SCENE_RECORD
    if record is None or record.get("scene_dir") != scene or record.get("fingerprint") != sha:
        write_json_atomic(path, {"scene_dir": scene, "fingerprint": sha, "claimed_utc": _utc_now()})
    return path


def prepare_out_dir(out_dir: str | os.PathLike, scene_dir: str | os.PathLike) -> None:
    """Before the first stage: fingerprint the scene, claim OUT, clear dead runs' temporaries."""
    from tagmap.hashing import fingerprint_inputs

    claim_out_dir(out_dir, scene_dir, fingerprint_inputs(scene_dir))
    remove_stale_stage_temporaries(out_dir)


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
    tmp = final.parent / f".{final.name}.tmp-{_host_pid_tag()}-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    try:
        yield tmp
        write_text_atomic(
            tmp / STAGE_RECORD,
            json.dumps({**(record or {}), "finished_utc": _utc_now()}, indent=1, default=json_default) + "\n",
        )
        remove_stale_temporaries(tmp)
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


def run_stage(
    out_dir: str | os.PathLike,
    scene_dir: str | os.PathLike,
    stage: str,
    stage_hash: str,
    options: Any,
    upstream: Mapping[str, str],
    inputs: Mapping[str, Any],
    *,
    note: Any = None,
    progress: Any = None,
) -> Any:
    """Run one stage into ``OUT/stages/<stage>-<hash>/`` and return its ``Outputs``.

    ``upstream``: the upstream stages' hashes (recorded); ``inputs``: their ``Outputs``;
    ``note(message)``: shows a stage's notes to the user (the build log records them always);
    ``progress(done, total, message)``: for a scheduler's UI.
    """
    from tagmap.hashing import STAGE_FORMAT_VERSION
    from tagmap.stages import StageContext, hash_values, stage_module

    module = stage_module(stage)
    final = stage_dir(out_dir, stage, stage_hash)
    remove_stale_stage_temporaries(out_dir)  # left by killed runs (dead pids only)
    started = time.perf_counter()
    append_build_log(out_dir, stage, stage_hash, "start")

    def stage_note(message: str, **fields: Any) -> None:
        append_build_log(out_dir, stage, stage_hash, "note", message=message, **fields)
        if note is not None:
            note(message)

    context = StageContext(Path(scene_dir).resolve(), final, stage_note, progress)
    record: dict[str, Any] = {
        "stage": stage,
        "hash": stage_hash,
        "format": STAGE_FORMAT_VERSION,
        "options": options.to_dict(),
        "hashed": hash_values(stage, options, scene_dir),
        "upstream": dict(upstream),
    }
    with building_stage_dir(final, record) as tmp:
        outputs = module.run(options, inputs, tmp, context)
        record["result"] = outputs.summary
    shutil.rmtree(context.partial_dir, ignore_errors=True)  # resumable work is merged into the folder
    append_build_log(out_dir, stage, stage_hash, "done", seconds=round(time.perf_counter() - started, 3))
    return module.read(final)


def partial_dir(out_dir: str | os.PathLike, stage: str, stage_hash: str) -> Path:
    final = stage_dir(out_dir, stage, stage_hash)
    return final.parent / f"{final.name}.partial"


# --- build log and status -------------------------------------------------------------------------
def append_build_log(out_dir: str | os.PathLike, stage: str, stage_hash: str, event: str, **info: Any) -> None:
    """Append one JSON line to OUT/build-log.jsonl (which stage ran, where, when)."""
    from tagmap.hashing import canonical_json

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
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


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


def is_published(out_dir: str | os.PathLike, run_hash: str) -> bool:
    """OUT holds the final artifacts of exactly this configuration."""
    out = Path(out_dir)
    status = read_build_status(out)
    if not status or status.get("status") != "ok" or status.get("run_hash") != run_hash:
        return False
    return all((out / name).exists() for name in (*FINAL_FILES, MANIFEST_FILE))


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


# --- manifest and publishing ----------------------------------------------------------------------
def build_run_manifest(
    scene_dir: str | os.PathLike,
    outputs: Mapping[str, Any],
    options: Mapping[str, Mapping[str, Any]],
    stage_hashes: Mapping[str, str],
) -> dict:
    """The manifest of a build: every stage's options, the tagger, inputs, scale and world up."""
    from tagmap.artifacts import CONVENTIONS, build_manifest
    from tagmap.hashing import fingerprint_inputs

    frames = outputs["ingest"].frames()
    poses_record = outputs["poses"].record()
    depth_record = outputs["depth"].record()
    tagging_record = outputs["tagging"].record()
    fingerprint = fingerprint_inputs(scene_dir)
    world_up = poses_record.get("world_up")
    conventions: dict[str, Any] = dict(CONVENTIONS)
    conventions["world_up"] = (
        {"vector": list(world_up), "source": "input (ground truth / gravity)"}
        if world_up
        else {"vector": None, "source": "SfM frame (up unknown)"}
    )
    scale_keys = (
        "source",
        "scale",
        "scale_source",
        "sfm_ran",
        "n_registered",
        "n_frames",
        "aligned_to_given",
        "alignment_residual_scale",
        "alignment_median_centre_error_m",
    )
    return build_manifest(
        scene={
            "scene_dir": str(Path(scene_dir).resolve()),
            "input_format": frames.source_format,
            "fingerprint": fingerprint.get("sha256"),
            "n_frames": len(frames),
            "dropped_frames": [vars(d) for d in frames.dropped],
            "frames": frames.metadata(),
        },
        conventions=conventions,
        tagger={
            **dict(tagging_record.get("tagger", {})),
            "id": tagging_record.get("tagger_id"),
            "options": tagging_record.get("options"),
            "crop_ensemble": tagging_record.get("crop_ensemble"),
            "crop_fractions": tagging_record.get("crop_fractions"),
        },
        parameters={stage: dict(p) for stage, p in options.items()},
        stages={stage: {"hash": h, "dir": f"{STAGES_DIR}/{stage}-{h}"} for stage, h in stage_hashes.items()},
        inputs={"scene": dict(fingerprint)},
        scale={k: poses_record.get(k) for k in scale_keys if k in poses_record},
        depth={k: depth_record.get(k) for k in ("n_viewpoints", "n_kept", "sources")},
        pose_graph=outputs["pose_graph"].record(),
        proposals={k: v for k, v in outputs["proposals"].record().items() if k != "params"},
    )


def _copy_file_atomic(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _replace_dir_atomic(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy folder ``src`` to ``dst``, replacing an old ``dst`` by two renames."""
    dst = Path(dst)
    tmp = dst.parent / f".{dst.name}.tmp-{_host_pid_tag()}-{uuid.uuid4().hex[:6]}"
    shutil.copytree(src, tmp)
    replace_dir(tmp, dst)


def publish_map(
    out_dir: str | os.PathLike,
    scene_dir: str | os.PathLike,
    outputs: Mapping[str, Any],
    options: Mapping[str, Mapping[str, Any]],
    stage_hashes: Mapping[str, str],
    run_hash: str,
) -> None:
    """Publish a finished build: the final files under their fixed names (each atomically), the
    final folders (``sparse/`` only when SfM ran; a stale one removed), then ``manifest.json``,
    then ``build-status.json`` and the build log's ``published`` line.

    ``outputs``: every stage's ``Outputs``; ``options``: every stage's ``Options.to_dict()``.
    """
    from tagmap.artifacts import write_manifest

    out = Path(out_dir)
    remove_stale_stage_temporaries(out)
    manifest = build_run_manifest(scene_dir, outputs, options, stage_hashes)
    for name, (stage, attr) in FINAL_FILES.items():
        _copy_file_atomic(getattr(outputs[stage], attr), out / name)
    for name, (stage, attr) in FINAL_DIRS.items():
        src = Path(getattr(outputs[stage], attr))
        if src.is_dir():
            _replace_dir_atomic(src, out / name)
        elif (out / name).is_dir():
            shutil.rmtree(out / name)
    write_manifest(out / MANIFEST_FILE, manifest)
    for p in out.iterdir():  # temporaries of an interrupted publish
        if p.name.startswith(".") and (".tmp" in p.name or ".old-" in p.name):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    write_build_status(out, "ok", run_hash, "built", str(Path(scene_dir).resolve()))
    append_build_log(out, "build", run_hash, "published")
