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

from tagmap.atomic import atomic_path, json_default, remove_stale_temporaries, replace_dir, write_text_atomic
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
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=json_default)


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
    return {
        "sha256": h.hexdigest(),
        "n_files": len(listing),
        "n_bytes": total,
        "method": "sha256 over relative file names, sizes and contents (hidden files excluded)",
    }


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
        raise InputError(
            f"{d}: scene folder is empty; put the images (and depth/poses) in it or pass another --scene-dir"
        )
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
            raise InputError(
                f"{record_path}: unreadable scene record; delete {out} or choose another --out-dir"
            ) from None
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
    write_text_atomic(
        record_path,
        json.dumps({"scene_dir": scene, "fingerprint": fingerprint.get("sha256"), "claimed_utc": _utc_now()}, indent=1)
        + "\n",
    )
    return record_path


# --------------------------------------------------------------------------------------------
# stage directories
# --------------------------------------------------------------------------------------------
def stage_dir(out_dir: str | os.PathLike, stage: str, stage_hash: str) -> Path:
    """A stage's folder, absolute: paths recorded inside stage outputs (undistorted images under
    OUT) must not depend on the working folder, nor be read against the scene folder."""
    return Path(out_dir).absolute() / STAGES_DIR / f"{stage}-{stage_hash}"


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
        write_text_atomic(
            tmp / STAGE_RECORD,
            json.dumps({**(record or {}), "finished_utc": _utc_now()}, indent=1, default=json_default) + "\n",
        )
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
    line = (
        canonical_json(
            {
                "stage": stage,
                "hash": stage_hash,
                "event": event,
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "utc": _utc_now(),
                **info,
            }
        )
        + "\n"
    )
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
    write_text_atomic(path, json.dumps(value, indent=1, default=json_default) + "\n")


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
    stats: dict[str, int] | None = None,
) -> list[TagRow]:
    """Tag ``items`` in fixed batches of ``batch_size``; one chunk file per batch.

    Batch k always holds items[k*B:(k+1)*B], so an interrupted run resumes exactly: a chunk file
    whose frame list matches is reused, every other batch is tagged and its chunk written
    atomically. Returns all (tag, viewpoint_id, confidence) rows in item order; ``stats`` (when
    given) receives the number of batches reused from chunk files and tagged now.
    """
    if batch_size < 1:
        raise InputError(f"batch size {batch_size}: must be at least 1; pass --batch-size 1 or more")
    chunk_dir = Path(chunk_dir)
    chunk_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(chunk_dir)
    n_batches = math.ceil(len(items) / batch_size)
    rows: list[TagRow] = []
    counts = {"batches": n_batches, "reused": 0, "tagged": 0}
    from tqdm import tqdm

    bar = tqdm(
        total=len(items),
        desc="tagging",
        unit="img",
        file=sys.stderr,
        leave=False,
        disable=None if sys.stderr.isatty() else False,
        mininterval=1.0,
    )
    try:
        for k in range(n_batches):
            batch = list(items[k * batch_size : (k + 1) * batch_size])
            ids = [it.viewpoint_id for it in batch]
            path = chunk_dir / chunk_name(k)
            doc = _read_chunk(path, ids)
            if doc is None:
                outputs = tag_batch([load_input(it) for it in batch])
                if len(outputs) != len(batch):
                    raise TagmapError(f"tagger returned {len(outputs)} results for a batch of {len(batch)} images")
                doc = {
                    "viewpoint_ids": ids,
                    "tags": [
                        [[str(t), None if c is None or not np.isfinite(c) else float(c)] for t, c in out]
                        for out in outputs
                    ],
                }
                write_text_atomic(path, json.dumps(doc) + "\n")
                counts["tagged"] += 1
            else:
                counts["reused"] += 1
            for vid, tags in zip(doc["viewpoint_ids"], doc["tags"]):
                rows.extend((t, vid, c) for t, c in tags)
            bar.update(len(batch))
            if progress is not None:
                progress(min((k + 1) * batch_size, len(items)), len(items), f"tagged batch {k + 1}/{n_batches}")
    finally:
        bar.close()
        if stats is not None:
            stats.update(counts)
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


# --------------------------------------------------------------------------------------------
# stages
# --------------------------------------------------------------------------------------------
FRAMES_FILE = "frames.json"
POSES_FILE = "poses.parquet"
POSES_RECORD = "poses.json"
DEPTH_VIEWPOINTS_FILE = "viewpoints.parquet"
DEPTH_RECORD = "depth.json"
TAGGING_FILE = "tag_rows.json"
TAGGING_RECORD = "tagging.json"
POSE_GRAPH_RECORD = "pose_graph.json"
PROPOSALS_RECORD = "proposals.json"
POSE_MODES = ("auto", "sfm", "sfm-aligned")


def run_ingest(scene_dir: str | os.PathLike, out_stage: Path, params: Mapping[str, Any]):
    """Stage 1: read the scene into one canonical frame table (``frames.json``)."""
    from tagmap.frames import write_frame_table
    from tagmap.ingest import ingest_scene

    frames = ingest_scene(scene_dir, **dict(params))
    if len(frames) == 0:
        raise InputError(f"{scene_dir}: no usable frames; add images to the folder (or drop --max-frames/--stride)")
    write_frame_table(out_stage / FRAMES_FILE, frames)
    return frames


def read_frames(ingest_stage: Path):
    from tagmap.frames import read_frame_table

    return read_frame_table(Path(ingest_stage) / FRAMES_FILE)


def _moved(path: str, tmp: Path, final: str | None) -> str:
    """A path inside the temporary stage folder, as it will be after the rename to ``final``."""
    if final is None:
        return path
    try:
        return str(Path(final) / Path(path).relative_to(tmp))
    except ValueError:
        return path


def resolve_image_path(frames, image_path: str) -> str:
    """A viewpoint's image path (relative to the scene folder when possible) made absolute."""
    p = Path(image_path)
    if p.is_absolute() or not frames.scene_dir:
        return str(p)
    return str(Path(frames.scene_dir) / p)


def _viewpoints_from_poses(
    frames, poses: Mapping[str, np.ndarray], intrinsics: Mapping[str, Any], image_paths: Mapping[str, str] | None = None
):
    """Viewpoints of the posed frames (image paths relative to the scene folder when inside it)."""
    from tagmap.viewpoints import Viewpoint, ViewpointTable

    scene_dir = Path(frames.scene_dir) if frames.scene_dir else None
    vps = []
    for f in frames:
        if f.frame_id not in poses:
            continue
        image_path = (image_paths or {}).get(f.frame_id, f.image_path)
        if scene_dir is not None:
            with contextlib.suppress(ValueError):
                image_path = Path(image_path).resolve().relative_to(scene_dir.resolve()).as_posix()
        vps.append(Viewpoint(f.frame_id, image_path, poses[f.frame_id], intrinsics[f.frame_id]))
    return ViewpointTable.from_viewpoints(vps)


def check_poses(frames) -> None:
    """Refuse NaN or non-rigid given poses with the frame named."""
    from tagmap.viewpoints import check_rigid

    for f in frames:
        if f.T_world_cam is None:
            continue
        reason = check_rigid(f.T_world_cam)
        if reason is not None:
            raise InputError(f"{f.image_path}: {reason} for frame {f.frame_id}; fix its pose file or pass --poses sfm")


def similarity_pose(T_world_cam: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A camera-to-world pose moved by the similarity x -> s R x + t (stays rigid)."""
    out = np.eye(4)
    out[:3, :3] = R @ T_world_cam[:3, :3]
    out[:3, 3] = s * R @ T_world_cam[:3, 3] + t
    return out


def run_poses(frames, out_stage: Path, params: Mapping[str, Any], log: Callable[[str], None] = print) -> dict:
    """Stage 2: camera poses. Given poses skip SfM (and say so); else pycolmap SfM.

    ``params["poses"]``: ``auto`` uses given poses when every frame has one, else SfM; ``sfm``
    ignores given poses; ``sfm-aligned`` runs SfM and then moves the metric SfM result onto the
    given poses with a similarity fitted to the camera centres (its residual scale, i.e. the error
    of SfM's own metric scale, and the centre error are recorded), so a map from SfM is in the
    ground-truth frame and comparable with it. A COLMAP model given as input needs ``scale`` or
    ``assume_metric``; its points feed the mesh and depth statistics.
    Writes ``poses.parquet`` (viewpoints without depth statistics), ``poses.json``,
    ``sfm_points.npz`` (SfM or input-model points) and, when SfM ran, the COLMAP model under
    ``sparse/`` (in SfM's metric frame, before any alignment).
    """
    from tagmap.artifacts import write_viewpoints

    mode = params.get("poses", "auto")
    if mode not in POSE_MODES:
        raise InputError(f"--poses {mode!r}: unknown; use one of {', '.join(POSE_MODES)}")
    check_poses(frames)
    record: dict[str, Any] = {"mode": mode, "world_up": frames.world_up}
    if mode == "auto" and frames.has_poses and frames.has_intrinsics:
        message = f"poses given by the input ({frames.source_format}); SfM skipped"
        log(message)
        poses, scale, scale_source = (
            frames.poses(),
            1.0,
            f"given poses ({frames.pose_convention or frames.source_format}), metric",
        )
        model = frames.extra.get("colmap_model") if frames.source_format == "colmap" else None
        if model is not None:
            # a COLMAP model is metric only when the user says so (or gives the scale)
            if params.get("scale") is not None:
                scale, scale_source = float(params["scale"]), "given (--scale) on the input COLMAP model"
            elif params.get("assume_metric"):
                scale_source = "metric_declared (--assume-metric) for the input COLMAP model"
            else:
                raise InputError(
                    f"{model}: a COLMAP model has no metric scale; pass --scale (metres per model "
                    "unit) or --assume-metric if it is already in metres"
                )
            poses = {fid: similarity_pose(T, scale, np.eye(3), np.zeros(3)) for fid, T in poses.items()}
            from tagmap.sfm import sfm_result_from_model

            points = sfm_result_from_model(model, frames, scale=scale, scale_source=scale_source)
            _write_sfm_points(out_stage, points, np.eye(4))  # mesh (Poisson) and depth statistics need them
            record["sfm_points_from"] = str(model)
        vt = _viewpoints_from_poses(frames, poses, frames.intrinsics())
        record.update(
            source="given",
            sfm_ran=False,
            message=message,
            scale=scale,
            scale_source=scale_source,
            n_registered=len(vt),
            n_frames=len(frames),
        )
    else:
        from dataclasses import replace

        from tagmap.sfm import run_sfm, similarity_align

        sfm_frames = frames.with_frames([replace(f, T_world_cam=None) for f in frames])
        sfm_params = {k: v for k, v in params.items() if k not in ("poses", "final_dir")}
        result = run_sfm(sfm_frames, out_stage, **sfm_params)
        for leftover in ("database.db", "database.db-wal", "database.db-shm"):
            (out_stage / leftover).unlink(missing_ok=True)  # large and not needed after mapping
        poses = dict(result.poses)
        summary = result.summary()
        summary.pop("model_dir", None)
        record.update(
            source="sfm",
            sfm_ran=True,
            scale=float(result.scale),
            scale_source=result.scale_source,
            n_registered=len(poses),
            n_frames=len(frames),
            unregistered=list(result.unregistered),
            sfm=summary,
            message=f"SfM registered {len(poses)}/{len(frames)} frames "
            f"(scale {result.scale:.4g}, {result.scale_source})",
        )
        log(record["message"])
        if not (frames.world_up and mode == "sfm-aligned"):
            record["world_up"] = None
        if mode == "sfm-aligned":
            given = frames.poses()
            common = [fid for fid in poses if fid in given]
            if len(common) < 3:
                raise InputError(
                    f"{frames.scene_dir}: --poses sfm-aligned needs given poses for at least 3 registered frames"
                )
            src = np.stack([poses[f][:3, 3] for f in common])
            dst = np.stack([given[f][:3, 3] for f in common])
            s, R, t = similarity_align(src, dst)
            poses = {fid: similarity_pose(T, s, R, t) for fid, T in poses.items()}
            err = np.linalg.norm(np.stack([poses[f][:3, 3] for f in common]) - dst, axis=1)
            S = np.eye(4)
            S[:3, :3], S[:3, 3] = s * R, t
            record.update(
                aligned_to_given=True,
                alignment_residual_scale=s,
                alignment_median_centre_error_m=float(np.median(err)),
                scale=float(result.scale) * s,
                scale_source=f"{result.scale_source}, then a similarity fit to the given poses "
                f"(residual scale {s:.4f})",
                points_transform=S.reshape(16).tolist(),
            )
            log(
                f"SfM aligned to the given poses: residual scale {s:.4f}, "
                f"median camera-centre error {np.median(err) * 100:.1f} cm"
            )
        final_dir = params.get("final_dir")
        image_paths = {fid: _moved(p, out_stage, final_dir) for fid, p in result.image_paths.items()}
        vt = _viewpoints_from_poses(frames, poses, dict(result.intrinsics), image_paths)
        _write_sfm_points(
            out_stage, result, np.asarray(record.get("points_transform", np.eye(4).reshape(16))).reshape(4, 4)
        )
    write_viewpoints(out_stage / POSES_FILE, vt)
    write_json(out_stage / POSES_RECORD, record)
    return record


SFM_POINTS_FILE = "sfm_points.npz"


def _write_sfm_points(out_stage: Path, result, transform: np.ndarray) -> None:
    """Keep the SfM points (world, metric) and which frames observe them, for stages 3 and 4."""
    arrays = {}
    for fid, pts in result.points_by_frame().items():
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        arrays[f"frame/{fid}"] = pts @ transform[:3, :3].T + transform[:3, 3]
    from tagmap.mesh import sfm_points_with_viewers

    pts, viewers = sfm_points_with_viewers(result)
    arrays["points"] = np.asarray(pts, dtype=np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]
    arrays["viewers"] = np.asarray(viewers, dtype=np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]
    with atomic_path(out_stage / SFM_POINTS_FILE, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def read_sfm_points(poses_stage: Path) -> tuple[dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
    """``({"points", "viewers"}, {frame_id: points it observes})`` of the poses stage, or Nones
    when SfM did not run."""
    p = Path(poses_stage) / SFM_POINTS_FILE
    if not p.exists():
        return None, None
    with np.load(p) as z:
        by_frame = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("frame/")}
        points = {"points": z["points"], "viewers": z["viewers"]}
    return points, by_frame


def read_poses(poses_stage: Path):
    from tagmap.artifacts import read_viewpoints

    return read_viewpoints(Path(poses_stage) / POSES_FILE), read_json(Path(poses_stage) / POSES_RECORD)


MESH_FILE = "mesh.ply"


def run_mesh(
    frames, viewpoints, sfm_points: Mapping[str, np.ndarray] | None, out_stage: Path, params: Mapping[str, Any]
) -> dict:
    """Stage 3: the scene mesh (TSDF fusion of depth, else Poisson on SfM points); empty = error.

    ``sfm_points``: ``{"points": (N, 3), "viewers": (N, 3)}`` from the poses stage (Poisson only).
    """
    from tagmap.mesh import build_mesh, write_mesh_atomic

    ids = [str(v) for v in viewpoints.viewpoint_id]
    sub = frames.with_frames([frames.by_id(v) for v in ids])
    poses = {vid: viewpoints.T_world_cam[i] for i, vid in enumerate(ids)}
    intr = {vid: viewpoints[i].intrinsics for i, vid in enumerate(ids)}
    points = viewers = None
    if sfm_points is not None and len(sfm_points.get("points", ())):
        points, viewers = sfm_points["points"], sfm_points["viewers"]
    mesh = build_mesh(
        sub,
        poses,
        intr,
        points_xyz=points,
        viewer_centers=viewers,
        **{k: v for k, v in params.items() if v is not None},
    )
    write_mesh_atomic(mesh, out_stage / MESH_FILE)
    return {
        "n_vertices": len(mesh.vertices),
        "n_triangles": len(mesh.triangles),
        "method": "tsdf" if sub.has_depth else "poisson",
    }


def read_mesh(mesh_stage: Path):
    from tagmap.mesh import read_mesh as _read

    return _read(Path(mesh_stage) / MESH_FILE)


def run_depth_filter(frames, viewpoints, mesh, sfm_points, out_stage: Path, params: Mapping[str, Any]) -> dict:
    """Stage 4: per-viewpoint depth statistics (sensor, else mesh raycast, else SfM points), far
    plane = 80th percentile (capped), and the depth filter (mean or median under ``min_depth_m``)."""
    from tagmap.artifacts import write_viewpoints
    from tagmap.depth import viewpoint_depth_stats
    from tagmap.filters import depth_filter_arrays

    ids = [str(v) for v in viewpoints.viewpoint_id]
    poses = {vid: viewpoints.T_world_cam[i] for i, vid in enumerate(ids)}
    intr = {vid: viewpoints[i].intrinsics for i, vid in enumerate(ids)}
    sub = frames.with_frames([frames.by_id(vid) for vid in ids])
    stats = viewpoint_depth_stats(
        sub,
        poses,
        intr,
        mesh=mesh,
        sfm_points=sfm_points,
        far_cap_m=float(params.get("far_cap_m", 10.0)),
        progress=True,
    )
    mean = np.array([stats[v].mean for v in ids], dtype=np.float64)
    median = np.array([stats[v].median for v in ids], dtype=np.float64)
    p80 = np.array([stats[v].p80 for v in ids], dtype=np.float64)
    far = np.array([stats[v].far_m for v in ids], dtype=np.float64)
    vt = viewpoints.select(np.arange(len(ids)))
    vt.depth_mean_m[:] = mean
    vt.depth_median_m[:] = median
    vt.depth_p80_m[:] = p80
    vt.far_m[:] = far
    if params.get("depth_filter", True):
        kept, reasons = depth_filter_arrays(mean, median, min_depth_m=float(params.get("min_depth_m", 0.6)))
    else:
        kept, reasons = np.ones(len(ids), dtype=bool), [None] * len(ids)
    vt.kept[:] = kept
    vt.filter_reason[:] = np.array(reasons, dtype=object)
    write_viewpoints(out_stage / DEPTH_VIEWPOINTS_FILE, vt)
    sources = {v: stats[v].source for v in ids}
    record = {
        "n_viewpoints": len(ids),
        "n_kept": int(kept.sum()),
        "sources": sorted(set(sources.values())),
        "source_by_viewpoint": sources,
    }
    write_json(out_stage / DEPTH_RECORD, record)
    return record


def read_depth_viewpoints(depth_stage: Path):
    from tagmap.artifacts import read_viewpoints

    return read_viewpoints(Path(depth_stage) / DEPTH_VIEWPOINTS_FILE)


def default_tagger_name(frames) -> str:
    """``labels`` for label-carrying scene folders, else the offline ImageNet tagger."""
    return "labels" if frames.has_labels and frames.instances_path else "efficientnet-lite0"


def tagger_options(name: str, frames, params: Mapping[str, Any]) -> dict:
    """Constructor options of the named tagger from the pipeline parameters (None = default)."""
    if name == "labels":
        keys = ("min_pixel_fraction", "false_positive_rate", "false_negative_rate", "seed")
        opts = {k: params.get(f"labels_{k}") for k in keys}
        opts["instances"] = frames.instances_path
    elif name in ("ram", "ram_plus"):
        opts = {
            "model": params.get("model"),
            "checkpoint": params.get("checkpoint"),
            "model_config": params.get("config"),
            "tag_list": params.get("tag_list"),
            "thresholds": params.get("thresholds"),
            "batch_size": params.get("batch_size"),
        }
    elif name == "efficientnet-lite0":
        opts = {"batch_size": params.get("batch_size"), "num_threads": params.get("threads")}
    else:
        opts = {}
    if name != "labels":
        opts["device"] = params.get("device")
    return {k: v for k, v in opts.items() if v not in (None, "")}


def run_tagging(
    frames,
    viewpoints,
    out_stage: Path,
    partial_dir: Path,
    params: Mapping[str, Any],
    progress: Progress | None = None,
    stats: dict[str, int] | None = None,
) -> dict:
    """Stage 5: tag the kept viewpoints with the (crop-ensembled) tagger in fixed batches.

    Chunk files go to ``partial_dir`` (one per batch, atomic) so a killed run resumes there;
    the merged rows are written to ``out_stage`` and ``partial_dir`` is removed at the end.
    """
    from tagmap.imaging import load_labels, load_rgb
    from tagmap.taggers import create_tagger
    from tagmap.taggers.base import TaggerInput

    name = params.get("tagger") or "auto"
    if name == "auto":
        name = default_tagger_name(frames)
    if name == "labels" and not frames.has_labels:
        raise InputError(
            f"{frames.scene_dir}: --tagger labels needs labels/ images (a label-carrying scene folder); "
            "pass another --tagger"
        )
    options = tagger_options(name, frames, params)
    tagger = create_tagger(name, **options)
    engine = tagger
    crops = tuple(float(c) for c in params.get("crop_fractions") or ())
    if params.get("crop_ensemble", True) and crops:
        from tagmap.filters import CropEnsemble

        engine = CropEnsemble(tagger, crop_fractions=crops)
    kept_rows = np.flatnonzero(viewpoints.kept)
    items = []
    for i in kept_rows:
        f = frames.by_id(str(viewpoints.viewpoint_id[i]))
        items.append(TagItem(f.frame_id, resolve_image_path(frames, str(viewpoints.image_path[i])), f.labels_path))

    def load(item: TagItem) -> TaggerInput:
        labels = load_labels(item.labels_path) if item.labels_path and name == "labels" else None
        return TaggerInput(image=load_rgb(item.image_path), labels=labels, path=item.image_path)

    rows = tag_in_chunks(
        items, engine.tag_batch, load, partial_dir, int(params.get("batch_size") or 8), progress, stats
    )
    write_json(out_stage / TAGGING_FILE, {"rows": [list(r) for r in rows]})
    record = {
        "tagger": tagger.describe(),
        "tagger_id": tagger.tagger_id,
        "tagger_name": name,
        "options": options,
        "crop_ensemble": engine is not tagger,
        "crop_fractions": list(crops),
        "n_tagged": len(items),
        "n_rows": len(rows),
    }
    write_json(out_stage / TAGGING_RECORD, record)
    return record


def read_tag_rows(tagging_stage: Path) -> list[TagRow]:
    return [tuple(r) for r in read_json(Path(tagging_stage) / TAGGING_FILE)["rows"]]


def run_export(viewpoints, rows: Sequence[TagRow], out_stage: Path) -> dict:
    """Stage 6: ``viewpoints.parquet`` and ``tags.parquet`` (the tag map)."""
    from tagmap.artifacts import save_map
    from tagmap.tag_map import TagMap

    tm = TagMap(viewpoints, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows])
    save_map(out_stage, tm)
    return {
        "n_viewpoints": len(viewpoints),
        "n_kept": int(viewpoints.kept.sum()),
        "n_tags": len(tm),
        "n_pairs": tm.n_pairs,
    }


def read_exported_map(export_stage: Path):
    from tagmap.artifacts import load_map

    return load_map(export_stage)


def run_pose_graph(tag_map, mesh, out_stage: Path, params: Mapping[str, Any]) -> dict:
    """Stage 7: nodes at the kept viewpoints' centres, collision-free edges within a radius."""
    from tagmap.artifacts import write_pose_graph
    from tagmap.posegraph import build_pose_graph

    nodes, edges, info = build_pose_graph(tag_map.viewpoints, mesh, radius_m=float(params.get("radius_m", 2.0)))
    write_pose_graph(out_stage, nodes, edges)
    info = dict(info or {})
    write_json(out_stage / POSE_GRAPH_RECORD, info)
    return info


def localization_params(params: Mapping[str, Any]):
    from tagmap.localize import LocalizationParams

    return LocalizationParams.from_dict({k: v for k, v in params.items() if v is not None})


def run_proposals(tag_map, out_stage: Path, params: Mapping[str, Any]) -> dict:
    """Stage 8: proposals of every tag (``proposals.parquet``)."""
    from tagmap.artifacts import PROPOSALS_FILE, write_proposals
    from tagmap.localize import localize_all

    lp = localization_params(params)
    table = localize_all(tag_map, lp, progress=True)
    write_proposals(out_stage / PROPOSALS_FILE, table)
    record = {
        "params": lp.to_dict(),
        "n_proposals": table.num_rows,
        "n_tags_with_proposals": len(set(table.column("tag").to_pylist())),
    }
    write_json(out_stage / PROPOSALS_RECORD, record)
    return record


# --------------------------------------------------------------------------------------------
# manifest and publishing
# --------------------------------------------------------------------------------------------
def build_run_manifest(
    scene_dir: str | os.PathLike,
    frames,
    fingerprint: Mapping[str, Any],
    stage_params: Mapping[str, Mapping[str, Any]],
    stage_hashes: Mapping[str, str],
    poses_record: Mapping[str, Any],
    depth_record: Mapping[str, Any],
    tagging_record: Mapping[str, Any],
    pose_graph_record: Mapping[str, Any],
    proposals_record: Mapping[str, Any],
) -> dict:
    """The manifest of a pipeline run: every stage's parameters, the tagger, inputs, scale, up."""
    from tagmap.artifacts import CONVENTIONS, build_manifest

    world_up = poses_record.get("world_up")
    conventions = dict(CONVENTIONS)
    conventions["world_up"] = (
        {"vector": list(world_up), "source": "input (ground truth / gravity)"}
        if world_up
        else {"vector": None, "source": "SfM frame (up unknown)"}
    )
    dropped = [vars(d) for d in frames.dropped]
    return build_manifest(
        scene={
            "scene_dir": str(Path(scene_dir).resolve()),
            "input_format": frames.source_format,
            "fingerprint": fingerprint.get("sha256"),
            "n_frames": len(frames),
            "dropped_frames": dropped,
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
        parameters={stage: dict(p) for stage, p in stage_params.items()},
        stages={stage: {"hash": h, "dir": f"{STAGES_DIR}/{stage}-{h}"} for stage, h in stage_hashes.items()},
        inputs={"scene": dict(fingerprint)},
        scale={
            k: poses_record.get(k)
            for k in (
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
            if k in poses_record
        },
        depth={k: depth_record.get(k) for k in ("n_viewpoints", "n_kept", "sources")},
        pose_graph=dict(pose_graph_record),
        proposals={k: v for k, v in proposals_record.items() if k != "params"},
    )


def copy_file_atomic(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def replace_dir_atomic(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy folder ``src`` to ``dst``, replacing an old ``dst`` by two renames."""
    dst = Path(dst)
    tmp = dst.parent / f".{dst.name}.tmp-{_host_pid_tag()}-{uuid.uuid4().hex[:6]}"
    shutil.copytree(src, tmp)
    replace_dir(tmp, dst)


def publish(
    out_dir: str | os.PathLike, files: Mapping[str, Path], dirs: Mapping[str, Path | None], manifest: Mapping[str, Any]
) -> None:
    """Copy the final artifacts to their fixed names in OUT (each atomically), then the manifest.

    ``files``: final name -> stage file; ``dirs``: final folder name -> stage folder, or None to
    remove a folder a previous configuration published (e.g. ``sparse/`` when SfM no longer runs).
    """
    from tagmap.artifacts import MANIFEST_FILE, write_manifest

    out = Path(out_dir)
    for name, src in files.items():
        copy_file_atomic(src, out / name)
    for name, src in dirs.items():
        if src is not None and Path(src).is_dir():
            replace_dir_atomic(src, out / name)
        elif (out / name).is_dir():
            shutil.rmtree(out / name)
    write_manifest(out / MANIFEST_FILE, manifest)
    for p in out.iterdir():  # temporaries of an interrupted publish
        if p.name.startswith(".") and (".tmp" in p.name or ".old-" in p.name):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def write_build_status(
    out_dir: str | os.PathLike, status: str, run_hash: str | None, message: str = "", scene_dir: str | None = None
) -> None:
    write_json(
        Path(out_dir) / BUILD_STATUS,
        {"status": status, "run_hash": run_hash, "message": message, "scene_dir": scene_dir, "utc": _utc_now()},
    )


def read_build_status(out_dir: str | os.PathLike) -> dict | None:
    p = Path(out_dir) / BUILD_STATUS
    if not p.exists():
        return None
    try:
        return read_json(p)
    except json.JSONDecodeError:
        return None


def leftover_temporaries(out_dir: str | os.PathLike) -> list[Path]:
    """Temporary files or folders under OUT (none should remain after a successful build)."""
    out = Path(out_dir)
    found = []
    for p in out.rglob("*"):
        n = p.name
        if (n.startswith(".") and (".tmp" in n or ".old-" in n)) or n.endswith(".partial") or "-luigi-tmp-" in n:
            found.append(p)
    return found
