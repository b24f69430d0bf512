"""Stage 6, export: the tag map itself, ``viewpoints.parquet`` and ``tags.parquet``, with the room
tags inferred from the objects each viewpoint shows (``room_inference``, ``tagmap.rooms``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import ExportOptions

UPSTREAM = ("depth", "tagging")
VIEWPOINTS_FILE = "viewpoints.stage.parquet"  # not the published names (globs over OUT)
TAGS_FILE = "tags.stage.parquet"


@dataclass(frozen=True)
class Outputs(StageOutputs):
    viewpoints_parquet: Path = stage_file(VIEWPOINTS_FILE)
    tags_parquet: Path = stage_file(TAGS_FILE)

    def tag_map(self):
        from tagmap.mapdir.artifacts import read_tag_map

        return read_tag_map(self.viewpoints_parquet, self.tags_parquet)


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: ExportOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    """Join the filtered viewpoints and the tag rows into the map's Parquet files."""
    from tagmap.mapdir.artifacts import write_tags, write_viewpoints
    from tagmap.tag_map import TagMap

    viewpoints = inputs["depth"].viewpoints()
    rows = inputs["tagging"].rows()
    tm = TagMap(viewpoints, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows])
    n_tagger_pairs = tm.n_pairs
    if options.room_inference:
        from tagmap.rooms import infer_room_tags, read_room_rules

        tm = infer_room_tags(tm, read_room_rules(options.room_rules), options.room_min_confidence)
        rooms = sorted({t for t, s in zip(tm.pairs()[0], tm.sources(), strict=True) if s is not None})
        context.note(
            f"room tags inferred from objects: {tm.n_pairs - n_tagger_pairs} rows ({', '.join(rooms) or 'none'})"
        )
    write_viewpoints(out_dir / VIEWPOINTS_FILE, tm.viewpoints)
    write_tags(out_dir / TAGS_FILE, tm)
    summary = {
        "n_viewpoints": len(viewpoints),
        "n_kept": int(viewpoints.kept.sum()),
        "n_tags": len(tm),
        "n_pairs": tm.n_pairs,
        "n_inferred_pairs": tm.n_pairs - n_tagger_pairs,
    }
    return Outputs.at(out_dir, summary)
