"""Stage 1 task: ingest the scene folder into one canonical frame table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build
from tagmap.errors import TagmapError

from tasks.base import StageTask


class Ingest(StageTask):
    """Detect the input format, read frames, poses, intrinsics and depth paths (``frames.json``).

    Its hash covers the input fingerprint (names, sizes and contents of the scene's files), so an
    edited scene re-ingests and everything downstream rebuilds.
    """

    stage = "ingest"

    def own_config(self) -> dict[str, Any]:
        config = self.stage_param_values(self.stage)
        config["scene_dir"] = str(Path(self.scene_dir).resolve())
        try:
            config["fingerprint"] = build.fingerprint_inputs(self.scene_dir)["sha256"]
        except TagmapError as exc:  # reported by run(), with the clear message
            config["fingerprint_error"] = str(exc)
        return config

    def run(self) -> None:
        fingerprint = build.fingerprint_inputs(self.scene_dir)
        build.claim_out_dir(self.out_dir, self.scene_dir, fingerprint)
        build.remove_stale_stage_temporaries(self.out_dir)
        super().run()

    def build(self, tmp: Path) -> dict[str, Any]:
        frames = build.run_ingest(self.scene_dir, tmp, self.stage_param_values(self.stage))
        return {
            "n_frames": len(frames),
            "source_format": frames.source_format,
            "n_dropped": len(frames.dropped),
            "dropped": [vars(d) for d in frames.dropped],
        }
