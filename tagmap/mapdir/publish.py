"""Publishing a finished build into its map directory OUT as one unit (docs/verify.md).

1. Every final file is written to a hidden temporary beside its fixed name (Parquet files with the
   run hash stamped into their ``tagmap`` metadata), and so is ``manifest.json``, which lists each
   file's sha256 and size, the run hash and the base folders of the viewpoints' images.
2. The build's lock entry says ``publishing`` (readers wait instead of refusing), then the
   temporaries are renamed over the fixed names back to back, the manifest last.
3. ``build-status.json`` says ok with the run hash, the build log gets its ``published`` line,
   superseded stage folders are pruned and the lock is released.

A kill at any point leaves the old map, the new map, or files that do not match the manifest:
every loader refuses those with one line saying how to rebuild, and the next build republishes.
Only temporaries named by this pipeline for its own final names, of dead processes, are removed.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tagmap.files import local_path
from tagmap.mapdir import buildlock
from tagmap.mapdir.atomic import json_default, remove_aside, remove_temporaries, replace_dir, temporary_path
from tagmap.mapdir.integrity import file_entry, listed_files, manifest_run_hash, parquet_run_hash
from tagmap.mapdir.workspace import (
    FINAL_DIRS,
    FINAL_FILES,
    MANIFEST_FILE,
    STAGE_RECORD,
    STAGES_DIR,
    append_build_log,
    read_build_status,
    write_build_status,
)


def _step(name: str) -> None:
    """A named point of publishing; does nothing (fault-injection tests kill the build here)."""


def build_run_manifest(
    scene_dir: str | os.PathLike,
    outputs: Mapping[str, Any],
    options: Mapping[str, Mapping[str, Any]],
    stage_hashes: Mapping[str, str],
) -> dict:
    """The manifest of a build: every stage's options, the tagger, inputs, scale and world up."""
    from tagmap.mapdir import artifacts
    from tagmap.mapdir.artifacts import CONVENTIONS, build_manifest
    from tagmap.mapdir.hashing import fingerprint_inputs

    frames = outputs["ingest"].frames()
    poses_record = outputs["poses"].record()
    depth_record = outputs["depth"].record()
    tagging_record = outputs["tagging"].record()
    fingerprint = fingerprint_inputs(scene_dir)
    world_up = poses_record.get("world_up")
    conventions: dict[str, Any] = dict(CONVENTIONS)
    conventions["world_up"] = (
        {"vector": list(world_up), "source": poses_record.get("world_up_source") or "input (ground truth / gravity)"}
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
    metric_scale = dict(poses_record.get("metric_scale") or {})
    if metric_scale:
        from tagmap.sfm.cues import check_object_sizes

        proposals = artifacts.read_proposals(outputs["proposals"].proposals_parquet)
        metric_scale["check"] = check_object_sizes(proposals, world_up)
    extra = {"metric_scale": metric_scale} if metric_scale else {}
    if poses_record.get("geometry") is not None:
        extra["geometry"] = poses_record["geometry"]
    return build_manifest(
        scene={
            "scene_dir": str(Path(scene_dir).resolve()),
            "input_format": frames.source_format,
            "fingerprint": fingerprint.get("sha256"),
            "n_frames": len(frames),
            "dropped_frames": [vars(d) for d in frames.dropped],
            "frames": frames.metadata(),
            "input": frames.extra.get("input"),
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
        keyframes=keyframes_summary(outputs["keyframes"].record()),
        **extra,
        depth={k: depth_record[k] for k in ("n_viewpoints", "n_kept", "sources", "default_far_m") if k in depth_record},
        pose_graph=outputs["pose_graph"].record(),
        proposals={k: v for k, v in outputs["proposals"].record().items() if k != "params"},
    )


KEYFRAME_KEYS = ("enabled", "why", "n_frames", "n_keyframes", "n_dropped")
KEYFRAME_RULE_KEYS = ("max_translation_m", "max_rotation_deg", "min_overlap", "reasons")


def keyframes_summary(record: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest's ``keyframes``: on or off and why, the counts and, when on, the rule."""
    keys = KEYFRAME_KEYS + (KEYFRAME_RULE_KEYS if record.get("enabled") else ())
    return {k: record[k] for k in keys if k in record}


def image_base(out_dir: Path, scene_dir: str | os.PathLike, image_paths: list[str]) -> dict[str, Any]:
    """Where the viewpoints' ``image_path`` values point: relative paths are relative to the scene
    folder; absolute ones lie in these folders (``stage_dirs``: stage folders of OUT holding
    undistorted images, which pruning keeps; ``folders``: anything else)."""
    out = out_dir.absolute()
    stage_dirs, folders = set(), set()
    for p in image_paths:
        path = Path(p)
        if not path.is_absolute():
            continue
        try:
            rel = path.relative_to(out)
        except ValueError:
            folders.add(str(path.parent))
            continue
        if len(rel.parts) >= 2 and rel.parts[0] == STAGES_DIR:
            stage_dirs.add(f"{STAGES_DIR}/{rel.parts[1]}")
    return {
        "relative_to": str(Path(scene_dir).resolve()),
        "stage_dirs": sorted(stage_dirs),
        "folders": sorted(folders)[:50],
    }


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _stage_manifest(tmp: Path, manifest: dict[str, Any], run_hash: str, files: Mapping[str, Any]) -> None:
    """Write the new manifest (run hash, the staged files' entries) to its temporary, synced."""
    manifest.update(run_hash=run_hash, files=dict(sorted(files.items())))
    tmp.write_text(json.dumps(manifest, indent=2, default=json_default) + "\n")
    _fsync(tmp)
    _step("staged manifest.json")


def _replace_staged(staged: list[tuple[Path, Path]]) -> None:
    """Move each staged temporary onto its final name (one ``os.replace`` each, in order)."""
    for tmp, final in staged:
        os.replace(tmp, final)
        _step(f"replaced {final.name}")


def publish_map(
    out_dir: str | os.PathLike,
    scene_dir: str | os.PathLike,
    outputs: Mapping[str, Any],
    options: Mapping[str, Mapping[str, Any]],
    stage_hashes: Mapping[str, str],
    run_hash: str,
    *,
    owner: buildlock.Owner | None = None,
    prune: bool = True,
) -> None:
    """Publish a finished build (module docstring). ``outputs``: every stage's ``Outputs``;
    ``options``: every stage's ``Options.to_dict()``; ``owner``: the lock's owner of this build
    (default this process); ``prune``: remove superseded stage folders afterwards."""
    from tagmap.mapdir import artifacts

    out = Path(out_dir)
    owner = owner or buildlock.Owner.this_process()
    buildlock.acquire(out, run_hash, owner)  # another running build is refused, naming it
    remove_temporaries(out, (*FINAL_FILES, *FINAL_DIRS, MANIFEST_FILE))  # an interrupted publish's, dead only
    manifest = build_run_manifest(scene_dir, outputs, options, stage_hashes)
    staged: list[tuple[Path, Path]] = []
    staged_dirs: dict[str, Path] = {}
    manifest_tmp = temporary_path(out / MANIFEST_FILE)
    try:
        files: dict[str, dict[str, Any]] = {}
        for name, (stage, attr) in FINAL_FILES.items():
            src, final = Path(getattr(outputs[stage], attr)), out / name
            tmp = temporary_path(final)
            staged.append((tmp, final))
            if name.endswith(".parquet"):
                artifacts.write_published(src, tmp, name[: -len(".parquet")], run_hash)
            else:
                shutil.copyfile(src, tmp)
            _fsync(tmp)
            files[name] = file_entry(tmp)
            _step(f"staged {name}")
        for name, (stage, attr) in FINAL_DIRS.items():
            src = Path(getattr(outputs[stage], attr))
            if src.is_dir():
                tmp = temporary_path(out / name)
                staged_dirs[name] = tmp
                shutil.copytree(src, tmp)
                for f in sorted(tmp.rglob("*")):
                    if f.is_file():
                        files[f"{name}/{f.relative_to(tmp).as_posix()}"] = file_entry(f)
                _step(f"staged {name}/")
        image_paths = [str(p) for p in artifacts.read_viewpoints(outputs["export"].viewpoints_parquet).image_path]
        manifest["images"] = image_base(out, scene_dir, image_paths)
        _stage_manifest(manifest_tmp, manifest, run_hash, files)
        buildlock.set_state(out, run_hash, "publishing")
        _replace_staged(staged)
        for name in FINAL_DIRS:
            if name in staged_dirs:
                replace_dir(staged_dirs.pop(name), out / name)
            elif (out / name).is_dir():
                remove_aside(out / name)
            _step(f"replaced {name}/")
        os.replace(manifest_tmp, out / MANIFEST_FILE)  # last: the map is now the new one
        _step("replaced manifest.json")
    except BaseException:
        for tmp, _final in staged:
            tmp.unlink(missing_ok=True)
        for tmp in staged_dirs.values():
            shutil.rmtree(tmp, ignore_errors=True)
        manifest_tmp.unlink(missing_ok=True)
        buildlock.set_state(out, run_hash, "building")
        raise
    write_build_status(out, "ok", run_hash, "built", str(Path(scene_dir).resolve()))
    append_build_log(out, "build", run_hash, "published")
    _step("status written")
    if prune:
        pruned = prune_stages(out, stage_hashes, manifest["images"]["stage_dirs"])
        if pruned:
            append_build_log(out, "build", run_hash, "pruned", folders=[p.name for p in pruned])
    buildlock.release(out, run=run_hash)


def is_published(out_dir: str | os.PathLike, run_hash: str) -> bool:
    """OUT holds the final artifacts of exactly this configuration, consistent: the status says
    ok with this run hash, the manifest is of this run and lists file hashes, and every listed
    file has its listed size (Parquet files: and carry the run hash). A map left mixed by a kill,
    or one published by an older tagmap (no file hashes), is not: the build republishes it."""
    from tagmap.errors import TagmapError
    from tagmap.mapdir.artifacts import read_manifest

    out = Path(out_dir)
    status = read_build_status(out)
    if not status or status.get("status") != "ok" or status.get("run_hash") != run_hash:
        return False
    try:
        manifest = read_manifest(out / MANIFEST_FILE)
    except TagmapError:
        return False
    files = listed_files(manifest)
    if files is None or manifest_run_hash(manifest) != run_hash:
        return False
    if any(name not in files for name in FINAL_FILES):
        return False
    for name, entry in files.items():
        p = out / name
        try:
            if p.stat().st_size != entry.get("bytes"):
                return False
        except OSError:
            return False
        if name.endswith(".parquet") and "/" not in name and parquet_run_hash(p) != run_hash:
            return False
    return True


def prune_stages(
    out_dir: str | os.PathLike, stage_hashes: Mapping[str, str], keep: list[str] | tuple[str, ...] = ()
) -> list[Path]:
    """Remove the stage folders of other configurations (and their ``.partial`` work) after a
    successful build: kept are this configuration's folders (what a re-run needs), the folders
    ``keep`` names (``stages/<name>``: images the map points into) and temporaries of live
    processes. A folder is first renamed to a hidden temporary, so a kill never leaves a folder
    that looks complete with files missing."""
    stages = Path(out_dir) / STAGES_DIR
    if not stages.is_dir():
        return []
    wanted = {f"{stage}-{h}" for stage, h in stage_hashes.items()}
    wanted |= {Path(k).name for k in keep}
    removed = []
    for p in sorted(stages.iterdir()):
        name = p.name
        if name.startswith("."):
            continue  # temporaries: a dead process's are removed by the next stage run
        base = name[: -len(".partial")] if name.endswith(".partial") else name
        if base in wanted or not p.is_dir():
            continue
        if not (p / STAGE_RECORD).is_file() and not name.endswith(".partial"):
            continue  # not a stage folder of this pipeline: leave it
        if remove_aside(p):
            removed.append(p)
    return removed


def republish_proposals(map_dir: str | os.PathLike, table: Any, params: Any) -> Path:
    """Replace a map's ``proposals.parquet`` with ``table`` (localized with ``params``) as part of
    the map: for a published map every Parquet file is restamped with a new run hash (derived
    from the map's and the parameters), the manifest records the parameters, the files' hashes
    and the new run hash, written last; the build lock keeps a running build out. A map without
    file hashes (another tool's, an older tagmap's) gets the file, and its manifest (if any) the
    parameters, with a warning that nothing else can be checked."""
    from datetime import UTC, datetime

    import pyarrow.parquet as pq

    from tagmap.mapdir import artifacts
    from tagmap.mapdir.hashing import config_hash
    from tagmap.mapdir.integrity import warn_once

    d = Path(map_dir)
    target = d / artifacts.PROPOSALS_FILE
    manifest = artifacts.read_manifest(d / MANIFEST_FILE)
    files = listed_files(manifest)
    if manifest is None or files is None:
        warn_once(d, "republish", f"{d}: the map lists no file hashes; writing {target.name} without them")
        artifacts.write_proposals(target, table)
        if manifest is not None:
            manifest.setdefault("parameters", {})["proposals"] = params.to_dict()
            artifacts.write_manifest(d / MANIFEST_FILE, manifest)
        return target
    old_run = manifest_run_hash(manifest) or ""
    new_run = config_hash("localize", params.hash_dict(), {"map": old_run})
    owner = buildlock.Owner.this_process()
    buildlock.acquire(d, new_run, owner)
    staged: list[tuple[Path, Path]] = []
    manifest_tmp = temporary_path(d / MANIFEST_FILE)
    try:
        names = sorted(n for n in files if n.endswith(".parquet") and "/" not in n and n != target.name)
        for name in names:  # read through the checks: a mixed map is refused, never restamped
            src = artifacts.read_table(d / name, name[: -len(".parquet")])
            tmp = temporary_path(d / name)
            staged.append((tmp, d / name))
            stamped = artifacts.conform(src, name[: -len(".parquet")], d / name, new_run)
            pq.write_table(stamped, local_path(tmp), compression="zstd")
            files[name] = file_entry(tmp)
            _step(f"staged {name}")
        tmp = temporary_path(target)
        staged.append((tmp, target))
        pq.write_table(artifacts.conform(table, "proposals", target, new_run), local_path(tmp), compression="zstd")
        files[target.name] = file_entry(tmp)
        for tmp, _final in staged:
            _fsync(tmp)
        manifest.setdefault("parameters", {})["proposals"] = params.to_dict()
        manifest["proposals"] = {
            "n_proposals": table.num_rows,
            "n_tags_with_proposals": len(set(table.column("tag").to_pylist())),
            "source": "tagmap localize --all",
            "republished_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "previous_run_hash": old_run,
        }
        _stage_manifest(manifest_tmp, manifest, new_run, files)
        buildlock.set_state(d, new_run, "publishing")
        _replace_staged(staged)
        os.replace(manifest_tmp, d / MANIFEST_FILE)
        _step("replaced manifest.json")
    except BaseException:
        for tmp, _final in staged:
            tmp.unlink(missing_ok=True)
        manifest_tmp.unlink(missing_ok=True)
        buildlock.release(d, owner=owner)
        raise
    if read_build_status(d) is not None:
        scene = (manifest.get("scene") or {}).get("scene_dir")
        write_build_status(d, "ok", new_run, f"proposals recomputed by tagmap localize --all (from {old_run})", scene)
        append_build_log(d, "localize", new_run, "published", previous_run_hash=old_run)
    buildlock.release(d, owner=owner)
    return target
