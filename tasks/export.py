"""Stage 6 task: the tag map itself (viewpoints.parquet, tags.parquet)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagmap import build

from tasks.base import StageTask
from tasks.depth_filter import DepthFilter
from tasks.tagging import Tagging


class Export(StageTask):
    """Join the filtered viewpoints and the tag rows into the map's Parquet files."""

    stage = "export"
    upstream = (DepthFilter, Tagging)

    def build(self, tmp: Path) -> dict[str, Any]:
        viewpoints = build.read_depth_viewpoints(self.input_path("depth"))
        rows = build.read_tag_rows(self.input_path("tagging"))
        return build.run_export(viewpoints, rows, tmp)
