"""Running one stage into its folder of OUT: the one place the stages meet the workspace.

``run_stage`` writes the stage into a hidden temporary folder (``building_stage_dir``), records
``stage.json`` last, renames the folder to ``OUT/stages/<stage>-<hash>/`` and logs start, notes and
done in the build log; both drivers (``tagmap.driver.build_map`` and the Luigi tasks of
``pipeline``) call it. It lives here, not in ``tagmap.mapdir``, so the map directory package never
imports the stages (docs/architecture.md, "The map directory package").
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tagmap.mapdir.atomic import remove_temporaries
from tagmap.mapdir.hashing import STAGE_FORMAT_VERSION
from tagmap.mapdir.workspace import STAGES_DIR, append_build_log, building_stage_dir, stage_dir
from tagmap.stages import StageContext, hash_values, stage_module
from tagmap.stages.process import run_stage_function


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
    """Run one stage into ``OUT/stages/<stage>-<hash>/`` (a temporary folder of the workspace,
    renamed when complete: ``tagmap.mapdir.workspace.building_stage_dir``) and return its ``Outputs``.

    ``upstream``: the upstream stages' hashes (recorded); ``inputs``: their ``Outputs``;
    ``note(message)``: shows a stage's notes to the user (the build log records them always);
    ``progress(done, total, message)``: for a scheduler's UI.
    """
    module = stage_module(stage)
    final = stage_dir(out_dir, stage, stage_hash)
    remove_temporaries(Path(out_dir) / STAGES_DIR)  # left by killed runs (dead pids only)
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
        ran = run_stage_function(stage, module, options, inputs, tmp, context)  # heavy stages: a child process
        record["result"] = ran.summary
    shutil.rmtree(context.partial_dir, ignore_errors=True)  # resumable work is merged into the folder
    seconds = round(time.perf_counter() - started, 3)
    append_build_log(out_dir, stage, stage_hash, "done", seconds=seconds, **ran.log_fields())
    return module.read(final)
