"""``tagmap clean OUT``: what a successful build's pruning leaves behind (docs/verify.md).

Removes, in a map directory made by the pipeline: stage folders (and ``.partial`` work) that the
published map does not use (none without a published map: they are resumable work),
temporaries of dead processes of this host named by the pipeline,
and registrations of dead builds in ``build.lock`` (``unlock``: also those of other hosts, which
cannot be checked from here). ``caches`` also removes ``cache/`` (embeddings, recomputed on
demand): the embedding caches tagmap wrote there, not other files. Never the published files,
``transcripts/``, evaluation reports or anything the pipeline did not make (one predicate,
``workspace.is_stage_entry`` / ``is_cache_entry``, as OUT reuse uses); never while a
live build holds OUT. A folder is cleaned only when it is a map directory of the pipeline: it
has ``tagmap-scene.json``, or holds only the pipeline's own files.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.mapdir import buildlock
from tagmap.mapdir.atomic import is_stale_temporary, remove_path
from tagmap.mapdir.integrity import read_manifest
from tagmap.mapdir.workspace import (
    CACHE_DIR,
    MANIFEST_FILE,
    SCENE_RECORD,
    STAGES_DIR,
    foreign_entries,
    is_cache_entry,
    is_stage_entry,
)


def _size(p: Path) -> int:
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def clean_out_dir(
    out_dir: str | os.PathLike, *, dry_run: bool = False, unlock: bool = False, caches: bool = False
) -> dict[str, Any]:
    """Clean OUT (module docstring); returns ``{"removed": [...], "bytes": n, "unlocked": [...]}``."""
    out = Path(out_dir)
    if not out.is_dir():
        raise InputError(f"{out}: not a folder; pass a map directory built by the pipeline")
    if not (out / SCENE_RECORD).is_file() and not ((out / STAGES_DIR).is_dir() and not foreign_entries(out)):
        raise InputError(f"{out}: not a map directory of the pipeline (no {SCENE_RECORD}); nothing to clean")
    live = [r for r in buildlock.holders(out) if not (unlock and r.owner.host != socket.gethostname())]
    if live:
        r = live[0]
        raise InputError(
            f"{out}: a build is running ({r.owner.describe()}, since {r.since_utc}); clean it when the build has "
            "finished"
            + (" (or pass --unlock if that host's build is dead)" if r.owner.host != socket.gethostname() else "")
        )
    unlocked = [] if dry_run else [f"{r.owner.describe()} (build {r.run})" for r in buildlock.clear(out, unlock)]
    manifest = read_manifest(out / MANIFEST_FILE) or {}
    keep = {Path(v.get("dir", "")).name for v in (manifest.get("stages") or {}).values() if isinstance(v, dict)}
    keep |= {Path(d).name for d in (manifest.get("images") or {}).get("stage_dirs", [])}
    candidates: list[Path] = []
    stages = out / STAGES_DIR
    for p in sorted(stages.iterdir()) if stages.is_dir() else ():
        base = p.name[: -len(".partial")] if p.name.endswith(".partial") else p.name
        if not is_stage_entry(p):
            continue  # not the pipeline's: never touched
        if is_stale_temporary(p.name) or (manifest and not p.name.startswith(".") and base not in keep):
            candidates.append(p)
    candidates += [p for p in sorted(out.iterdir()) if is_stale_temporary(p.name)]
    cache = out / CACHE_DIR
    if caches and cache.is_dir() and not cache.is_symlink():
        candidates += [p for p in sorted(cache.iterdir()) if is_cache_entry(p)]
    removed, total = [], 0
    for p in candidates:
        total += _size(p)
        removed.append(str(p.relative_to(out)))
        if dry_run:
            continue
        remove_path(p)
    if caches and not dry_run and cache.is_dir() and not cache.is_symlink() and not any(cache.iterdir()):
        cache.rmdir()
    note = "" if manifest else "no published map (manifest.json): stage folders kept, they are resumable work"
    return {
        "out_dir": str(out),
        "removed": removed,
        "bytes": total,
        "unlocked": unlocked,
        "dry_run": dry_run,
        "note": note,
    }
