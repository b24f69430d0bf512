"""Build a map without Luigi: ``build_map(scene_dir, out_dir, options) -> out_dir``.

Runs the stages of ``tagmap.stages`` in order into the same stage folders, with the same hashes,
as the Luigi tasks of ``pipeline`` (``BuildTagMap``), then publishes the final artifacts; a
finished stage folder is reused, and a build whose configuration is already published does
nothing. For notebooks, tests and scripts::

    from tagmap.driver import build_map
    from tagmap.stages.options import BuildOptions

    build_map("scene", "out", BuildOptions.from_flat(poses="sfm-aligned", tagger="labels"))

Luigi adds what one process cannot: parallel workers, many scenes (``BuildTagMaps``) and a
central scheduler across machines (docs/pipeline.md).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from tagmap.errors import TagmapError
from tagmap.stages import STAGES, UPSTREAM, run_hash, stage_hashes, stage_module
from tagmap.stages.options import BuildOptions
from tagmap.stages.runner import run_stage


def _print_note(message: str) -> None:
    print(f"tagmap: {message}", file=sys.stderr, flush=True)


def build_map(
    scene_dir: str | os.PathLike, out_dir: str | os.PathLike, options: BuildOptions | None = None, *, note: Any = None
) -> Path:
    """Build (or bring up to date) the map directory ``out_dir`` of ``scene_dir``; returns it.

    ``note(message)`` shows the stages' notes (default: ``tagmap: ...`` lines on stderr). Errors
    users can act on raise :class:`~tagmap.errors.TagmapError` (one line) after recording the
    failure in ``build-status.json`` of an OUT this scene owns.
    """
    from tagmap.mapdir import buildlock, publish, workspace
    from tagmap.stages import process
    from tagmap.stages.tagging import needs_torch

    options = options or BuildOptions()
    out = Path(out_dir)
    stage_options = options.stages()
    hashes = stage_hashes(scene_dir, stage_options)
    published = run_hash(hashes)
    if publish.is_published(out, published):
        return out
    owner = buildlock.Owner.this_process()
    try:
        workspace.prepare_out_dir(out, scene_dir, published, owner)  # a running build of OUT: refused
        outputs: dict[str, Any] = {}
        for stage in STAGES:
            final = workspace.stage_dir(out, stage, hashes[stage])
            if workspace.stage_complete(final):
                outputs[stage] = stage_module(stage).read(final)
            else:
                outputs[stage] = run_stage(
                    out,
                    scene_dir,
                    stage,
                    hashes[stage],
                    stage_options[stage],
                    {u: hashes[u] for u in UPSTREAM[stage]},
                    {u: outputs[u] for u in UPSTREAM[stage]},
                    note=note or _print_note,
                )
            tagging_done = workspace.stage_complete(workspace.stage_dir(out, "tagging", hashes["tagging"]))
            if stage == "ingest" and not tagging_done and needs_torch(options.tagging, outputs["ingest"].frames()):
                process.prewarm("tagging")  # torch loads in its child while the next stages run
        publish.publish_map(out, scene_dir, outputs, options.to_dict(), hashes, published, owner=owner)
    except buildlock.BuildLockedError:
        raise  # the running build's OUT: its status is not ours to write
    except TagmapError as exc:
        workspace.record_failure(out, scene_dir, exc)
        raise
    finally:
        process.discard_prewarmed()
        buildlock.release(out, owner=owner)
    return out
