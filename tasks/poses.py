"""Stage 2 task: camera poses (given by the input, or pycolmap SfM)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.ingest import Ingest


class Poses(StageTask):
    """Use the input's poses (SfM skipped, and the log says so) or run SfM with a metric scale."""

    stage = "poses"
    upstream = (Ingest,)

    def build(self, tmp: Path) -> dict[str, Any]:
        frames = build.read_frames(self.input_path("ingest"))
        params = self.stage_param_values(self.stage)
        sfm = {
            "poses": params["poses"],
            "matching": params["sfm_matching"],
            "camera_mode": params["sfm_camera_mode"],
            "max_image_size": params["sfm_max_image_size"],
            "min_registered": params["sfm_min_registered"],
            "seed": params["sfm_seed"],
            "scale": params["scale"],
            "assume_metric": params["assume_metric"],
            "final_dir": str(self.stage_path),
        }

        def log(message: str) -> None:
            self.set_status_message(f"poses: {message}")
            build.append_build_log(self.out_dir, self.stage, self.stage_hash, "note", message=message)
            print(f"tagmap: {message}", flush=True)

        record = build.run_poses(frames, tmp, sfm, log=log)
        return {k: record.get(k) for k in ("source", "sfm_ran", "n_registered", "n_frames", "scale_source", "message")}
