"""Stage 5 task: tagging with the crop ensemble, in fixed batches that survive a kill."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.depth_filter import DepthFilter
from tasks.ingest import Ingest


class Tagging(StageTask):
    """Tag every kept viewpoint. One chunk file per batch in ``stages/tagging-<hash>.partial/``.

    ``resources = {"gpu": 1}``: with ``[resources] gpu: 1`` in luigi.cfg (or on luigid) at most
    one tagging task runs at a time per GPU, however many workers there are.
    """

    stage = "tagging"
    upstream = (Ingest, DepthFilter)
    resources = {"gpu": 1}

    @property
    def partial_path(self) -> Path:
        return self.stage_path.parent / f"{self.stage_path.name}.partial"

    def build(self, tmp: Path) -> dict[str, Any]:
        frames = build.read_frames(self.input_path("ingest"))
        viewpoints = build.read_depth_viewpoints(self.input_path("depth"))
        p = self.stage_param_values(self.stage)
        params = {
            "tagger": p["tagger"],
            "model": p.get("tagger_model"),
            "checkpoint": p["tagger_checkpoint"],
            "config": p["tagger_config"],
            "tag_list": p["tag_list"],
            "thresholds": p["thresholds"],
            "device": p["tagger_device"],
            "threads": p["tagger_threads"],
            "batch_size": p["batch_size"],
            "crop_ensemble": p["crop_ensemble"],
            "crop_fractions": p["crop_fractions"],
            **{k: p[k] for k in p if k.startswith("labels_")},
        }
        stats: dict[str, int] = {}
        record = build.run_tagging(
            frames, viewpoints, tmp, self.partial_path, params, progress=self.progress, stats=stats
        )
        build.append_build_log(
            self.out_dir,
            self.stage,
            self.stage_hash,
            "note",
            message=f"tagged {stats.get('tagged', 0)} batches, reused {stats.get('reused', 0)} from chunk files",
            **stats,
        )
        return {k: record[k] for k in ("tagger_id", "n_tagged", "n_rows", "crop_ensemble")}

    def run(self) -> None:
        super().run()
        shutil.rmtree(self.partial_path, ignore_errors=True)  # chunks are merged into the stage folder
