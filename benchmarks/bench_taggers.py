"""Throughput of the default tagger (EfficientNet-Lite0): single pass vs crop ensemble.

Images per second through ``tag_batch`` (preprocessing of the full image and its crop grid,
forward pass, tag mapping) at batch 1 and 8, one torch thread, on real 640x480 7-Scenes frames
already decoded in memory. The crop ensemble (full image + 5 % and 10 % crops, every crop with
its own grid, all in one forward pass per batch) should cost at most 3.2x one pass. Single pass
and ensemble are timed alternately; medians of several repetitions are reported (the cost is the
median of the per-repetition ratios), after one warm-up. The labels tagger (no model) is
timed too, on 640x480 label images. Run:

    .venv/bin/python benchmarks/bench_taggers.py [--repeats 5] [--images 16] [--threads 1] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from tagmap.filters import CropEnsemble
from tagmap.imaging import load_rgb
from tagmap.taggers import create_tagger
from tagmap.taggers.base import TaggerInput

SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
FRAMES = SHARED / "7scenes_redkitchen_tsdf_subset" / "frames"


def _times(tagger, inputs: list[TaggerInput], batch: int) -> tuple[float, float]:
    """(wall, CPU) seconds of tagging ``inputs`` in calls of ``batch`` images.

    CPU time (user + system of this process) is what the work costs; on a machine shared with
    other jobs wall time also holds the waits for a core."""
    wall, cpu = time.perf_counter(), time.process_time()
    for start in range(0, len(inputs), batch):
        tagger.tag_batch(inputs[start : start + batch])
    return time.perf_counter() - wall, time.process_time() - cpu


def _seconds(tagger, inputs: list[TaggerInput], batch: int) -> float:
    return _times(tagger, inputs, batch)[0]


def images_per_second(tagger, inputs: list[TaggerInput], batch: int, repeats: int) -> float:
    """Median images/s over ``repeats`` runs tagging ``inputs`` in calls of ``batch`` images."""
    _seconds(tagger, inputs, batch)  # warm-up
    return statistics.median(len(inputs) / _seconds(tagger, inputs, batch) for _ in range(repeats))


def paired_rates(single, ensemble, inputs: list[TaggerInput], batch: int, repeats: int) -> tuple[float, ...]:
    """Median wall images/s of ``single`` and ``ensemble``, and the median per-repetition cost
    ratio ensemble / single in wall time and in CPU time.

    The two are timed alternately, so on a shared machine both see the same background load
    and the ratios are much steadier than a ratio of separately measured medians."""
    _times(single, inputs, batch)
    _times(ensemble, inputs, batch)
    pairs = [(_times(single, inputs, batch), _times(ensemble, inputs, batch)) for _ in range(repeats)]
    wall_single = statistics.median(s[0] for s, _ in pairs)
    wall_ensemble = statistics.median(e[0] for _, e in pairs)
    wall_ratio = statistics.median(e[0] / s[0] for s, e in pairs)
    cpu_ratio = statistics.median(e[1] / s[1] for s, e in pairs)
    cpu_ms = statistics.median(s[1] for s, _ in pairs) / len(inputs) * 1000.0
    return len(inputs) / wall_single, len(inputs) / wall_ensemble, wall_ratio, cpu_ratio, cpu_ms


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--images", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true", help="fewer images and repeats (8 images, 3 repeats)")
    args = parser.parse_args(argv)
    if args.quick:
        args.images, args.repeats = 8, 3
    torch.set_num_threads(args.threads)

    paths = sorted(FRAMES.glob("frame-*.color.jpg"))[:: max(1, 200 // args.images)][: args.images]
    inputs = [TaggerInput(image=load_rgb(p), path=str(p)) for p in paths]
    print(
        f"{len(inputs)} 7-Scenes frames 640x480, {args.threads} torch thread(s), device {args.device}, "
        f"median of {args.repeats} runs"
    )

    rows = []
    for batch in (1, 8):
        tagger = create_tagger("efficientnet-lite0", batch_size=batch, device=args.device)
        rows.append((batch, *paired_rates(tagger, CropEnsemble(tagger), inputs, batch, args.repeats)))

    # labels tagger: no model, just bincounts over label images of the same size
    with tempfile.TemporaryDirectory() as tmp:
        table = Path(tmp) / "t.json"
        table.write_text(json.dumps({str(i): f"c{i % 40}" for i in range(1, 201)}))
        labels_tagger = create_tagger("labels", label_table=table)
        rng = np.random.default_rng(0)
        label_inputs = [
            TaggerInput(i.image, rng.integers(0, 201, size=(480, 640)).astype(np.uint16), i.path) for i in inputs
        ]
        labels_rate = images_per_second(labels_tagger, label_inputs, 8, args.repeats)

    print()
    print(
        "| tagger | batch | single pass img/s | crop ensemble img/s | ensemble cost, wall (x one pass) | ensemble "
        "cost, CPU time | single pass CPU ms/img |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for batch, single, ensemble, wall_cost, cpu_cost, cpu_ms in rows:
        print(
            f"| efficientnet-lite0 (full + 2x2 grid) | {batch} | {single:.2f} | {ensemble:.2f} | {wall_cost:.2f} | "
            f"{cpu_cost:.2f} | {cpu_ms:.0f} |"
        )
    print(f"| labels (640x480, 200 ids) | 8 | {labels_rate:.1f} | | | | |")
    worst = max(row[4] for row in rows)
    print(
        f"\nensemble CPU cost at most {worst:.2f}x one pass ({'within' if worst <= 3.2 else 'OVER'} the 3.2x budget); "
        "wall-time ratios also carry the machine's background load"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
