"""Stage 8, proposals: voxel voting + DBSCAN for every tag of the map (``proposals.parquet``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagmap.localization.options import LocalizationOptions
from tagmap.mapdir.atomic import write_json_atomic
from tagmap.stages import StageContext, StageOutputs, stage_file

UPSTREAM = ("export",)
PROPOSALS_FILE = "proposals.stage.parquet"  # not the published name
RECORD_FILE = "proposals.json"


@dataclass(frozen=True)
class Outputs(StageOutputs):
    proposals_parquet: Path = stage_file(PROPOSALS_FILE)
    record_json: Path = stage_file(RECORD_FILE)


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: LocalizationOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from tagmap.localization import localize_all
    from tagmap.mapdir.artifacts import write_proposals

    tag_map = inputs["export"].tag_map()
    table = localize_all(tag_map, options, progress=True)
    write_proposals(out_dir / PROPOSALS_FILE, table)
    record = {
        "params": options.to_dict(),
        "n_proposals": table.num_rows,
        "n_tags_with_proposals": len(set(table.column("tag").to_pylist())),
    }
    write_json_atomic(out_dir / RECORD_FILE, record)
    summary = {k: record[k] for k in ("n_proposals", "n_tags_with_proposals")}
    return Outputs.at(out_dir, summary)
