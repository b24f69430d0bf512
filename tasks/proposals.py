"""Stage 8 task: precomputed proposals for every tag."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.export import Export


class Proposals(StageTask):
    """``proposals.parquet``: voxel voting + DBSCAN for every tag of the map in one call."""

    stage = "proposals"
    upstream = (Export,)

    def build(self, tmp: Path) -> dict[str, Any]:
        tag_map = build.read_exported_map(self.input_path("export"))
        p = self.stage_param_values(self.stage)
        record = build.run_proposals(tag_map, tmp, p)
        return {k: record[k] for k in ("n_proposals", "n_tags_with_proposals")}
