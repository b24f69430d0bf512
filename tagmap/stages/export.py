"""Stage 6, export: the tag map itself, ``viewpoints.parquet`` and ``tags.parquet``."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagmap.stages import StageContext, recorded_summary
from tagmap.stages.options import ExportOptions

UPSTREAM = ("depth", "tagging")
VIEWPOINTS_FILE = "viewpoints.parquet"
TAGS_FILE = "tags.parquet"


@dataclass(frozen=True)
class Outputs:
    stage_dir: Path
    viewpoints_parquet: Path
    tags_parquet: Path
    summary: dict[str, Any] = field(default_factory=dict, compare=False)

    def tag_map(self):
        from tagmap.artifacts import load_map

        return load_map(self.stage_dir)


def read(stage_dir: Path) -> Outputs:
    d = Path(stage_dir)
    return Outputs(d, d / VIEWPOINTS_FILE, d / TAGS_FILE, recorded_summary(d))


def run(options: ExportOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    """Join the filtered viewpoints and the tag rows into the map's Parquet files."""
    from tagmap.artifacts import save_map
    from tagmap.tag_map import TagMap

    viewpoints = inputs["depth"].viewpoints()
    rows = inputs["tagging"].rows()
    tm = TagMap(viewpoints, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows])
    save_map(out_dir, tm)
    summary = {
        "n_viewpoints": len(viewpoints),
        "n_kept": int(viewpoints.kept.sum()),
        "n_tags": len(tm),
        "n_pairs": tm.n_pairs,
    }
    return dataclasses.replace(read(out_dir), summary=summary)
