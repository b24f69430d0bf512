"""Stage 1, ingest: read the scene folder into one canonical frame table (``frames.json``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import IngestOptions

UPSTREAM: tuple[str, ...] = ()
FRAMES_FILE = "frames.json"
UNDISTORTED_DIR = "undistorted"
DERIVED_DIR = "derived"  # files a reader makes from the input (decoded video frames, masked depth)


def _moved(path: str, tmp: Path, final: Path) -> str:
    """A path inside the temporary stage folder, as it will be after the rename to ``final``."""
    try:
        return str(final / Path(path).relative_to(tmp))
    except ValueError:
        return path


@dataclass(frozen=True)
class Outputs(StageOutputs):
    frames_json: Path = stage_file(FRAMES_FILE)

    def frames(self):
        from tagmap.frames import read_frame_table

        return read_frame_table(self.frames_json)


def run(options: IngestOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    """Detect the format, read frames, poses, intrinsics and depth paths, validate every frame."""
    from tagmap.frames import write_frame_table
    from tagmap.ingest import ingest_scene

    # non-pinhole COLMAP / nerfstudio frames are undistorted into this stage folder (its hash
    # covers the inputs' content: an edited model is undistorted anew; nothing in a shared place)
    from tagmap.readers.common import describe_input

    frames = ingest_scene(
        context.scene_dir,
        **options.to_dict(),
        undistort_dir=out_dir / UNDISTORTED_DIR,
        work_dir=out_dir / DERIVED_DIR,
    )
    context.note(describe_input(frames.extra["input"]))
    for f in frames.frames:  # paths as they will be once the temporary folder is renamed
        f.image_path = _moved(f.image_path, out_dir, context.final_dir)
        if f.depth_path is not None:
            f.depth_path = _moved(f.depth_path, out_dir, context.final_dir)
    for key in ("undistorted_images", "colmap_model", "colmap_images", "decoded_dir"):
        if isinstance(frames.extra.get(key), str):
            frames.extra[key] = _moved(frames.extra[key], out_dir, context.final_dir)
    if len(frames) == 0:
        raise InputError(
            f"{context.scene_dir}: no usable frames; add images to the folder (or drop --max-frames/--stride)"
        )
    write_frame_table(out_dir / FRAMES_FILE, frames)
    summary = {
        "n_frames": len(frames),
        "source_format": frames.source_format,
        "n_dropped": len(frames.dropped),
        "input": frames.extra["input"],
        "dropped": [vars(d) for d in frames.dropped],
    }
    return Outputs.at(out_dir, summary)


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)
