"""Canonical JSON, stage hashes and input fingerprints.

A stage's folder ``OUT/stages/<stage>-<hash>/`` is named by :func:`config_hash` of the stage's
significant options (``Options.hash_dict``) AND the hashes of the stages it reads, so a changed
setting gives new folders for exactly the affected stages and never reuses a stale one.
``STAGE_FORMAT_VERSION`` is part of every hash: it is bumped whenever what a stage writes, or how
its hash is made, changes, so existing OUT folders rebuild once (docs/pipeline.md).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.mapdir.atomic import json_default

# 1: the first pipeline; 2: options objects (issue 11): per-stage options, the tagger's
# implementation version and registered checkpoint sha256 in the tagging hash, tagger threads out;
# 3: trust (issue 10): stage files named `*.stage.parquet` / `mesh.stage.ply` (never mistaken for
# the published ones), undistorted COLMAP / nerfstudio images inside the ingest stage folder, the
# tagger device out of the hash (its numerics in), --images-dir and --up in the ingest options;
# 4: real scans (issue 22): layout readers (frames.json records the input), given poses without
# depth triangulate points, the far-plane stand-in mesh and the default far plane
#    and hostile inputs (issue 20): tag names checked at the edge (instances.json classes, label tables,
# tag lists, class tables and every tagger output: whitespace normalised, others refused), so a
# stage folder of before may hold a name the readers of the published map would not serve
#    and the poses stage records metric_scale, the estimated world up and the geometry report; SfM
# shares cameras per folder / size / EXIF, bounds focal lengths and runs the mapper
# single-threaded (new options); the scale of a model without depth is estimated
# 5: builds near the floor (issue 18): the keyframes stage (mesh, depth and everything after see
# only keyframes), SfM matching and extraction settings, tagging forward passes of fixed size
STAGE_FORMAT_VERSION = 5
HASH_LENGTH = 12


def canonical_json(value: Any) -> str:
    """Deterministic JSON (sorted keys, no whitespace) of parameters, for hashing."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=json_default)


def config_hash(stage: str, params: Mapping[str, Any], upstream: Mapping[str, str] | None = None) -> str:
    """Hash of a stage's own parameters and its upstream stages' hashes (12 hex digits).

    Including the upstream hashes chains the stages: changing a parameter of stage k changes
    the hash of k and of every stage that reads k's output, and no other.
    """
    doc = {"stage": stage, "format": STAGE_FORMAT_VERSION, "params": dict(params), "upstream": dict(upstream or {})}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()[:HASH_LENGTH]


# a folder holding any of these is a map directory of the pipeline (an OUT inside the scene
# folder, `--scene-dir . --out-dir out`): never an input (``workspace`` names them)
MAP_DIR_MARKERS = ("tagmap-scene.json", "build.lock", "build-log.jsonl")


def _listing(scene_dir: Path) -> list[tuple[str, int, int]]:
    """(relative name, size, mtime) of every regular, non-hidden file of the scene folder, except
    inside map directories of the pipeline; FIFOs, sockets and devices are skipped with a warning
    (reading one would hang)."""
    import logging
    import stat

    files = []
    for root, dirs, names in os.walk(scene_dir):
        here = Path(root)
        dirs[:] = sorted(
            d for d in dirs if not d.startswith(".") and not any((here / d / m).exists() for m in MAP_DIR_MARKERS)
        )
        for name in sorted(names):
            if name.startswith("."):
                continue
            p = here / name
            try:
                st = p.stat()
            except OSError as exc:
                logging.getLogger("tagmap").warning("%s: skipped in the input fingerprint (%s)", p, exc.strerror)
                continue
            if not stat.S_ISREG(st.st_mode):
                logging.getLogger("tagmap").warning(
                    "%s: not a regular file (a FIFO, socket or device); skipped in the input fingerprint", p
                )
                continue
            files.append((p.relative_to(scene_dir).as_posix(), st.st_size, st.st_mtime_ns))
    return files


@functools.lru_cache(maxsize=64)
def _fingerprint_cached(scene_dir: str, listing: tuple[tuple[str, int, int], ...]) -> dict:
    h = hashlib.sha256()
    total = 0
    for rel, size, _mtime in listing:
        h.update(rel.encode() + b"\0" + str(size).encode() + b"\0")
        try:
            with open(Path(scene_dir) / rel, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise InputError(
                f"{Path(scene_dir) / rel}: cannot be read ({exc.strerror or exc}); check its permissions"
            ) from None
        total += size
    return {
        "sha256": h.hexdigest(),
        "n_files": len(listing),
        "n_bytes": total,
        "method": (
            "sha256 over relative file names, sizes and contents (hidden files, non-regular files and map "
            "directories of the pipeline excluded)"
        ),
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
