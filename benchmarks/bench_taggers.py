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


def _seconds(tagger, inputs: list[TaggerInput], batch: int) -> float:
    """Wall time of tagging ``inputs`` in calls of ``batch`` images."""
    t0 = time.perf_counter()
    for start in range(0, len(inputs), batch):
        tagger.tag_batch(inputs[start : start + batch])
    return time.perf_counter() - t0


def images_per_second(tagger, inputs: list[TaggerInput], batch: int, repeats: int) -> float:
    """Median images/s over ``repeats`` runs tagging ``inputs`` in calls of ``batch`` images."""
    _seconds(tagger, inputs, batch)  # warm-up
    return statistics.median(len(inputs) / _seconds(tagger, inputs, batch) for _ in range(repeats))


def paired_rates(single, ensemble, inputs: list[TaggerInput], batch: int, repeats: int) -> tuple[float, float, float]:
    """Median images/s of ``single`` and ``ensemble`` and the median per-repetition cost ratio.

    The two are timed alternately, so on a shared machine both see the same background load
    and the ratio is much steadier than a ratio of separately measured medians."""
    _seconds(single, inputs, batch)
    _seconds(ensemble, inputs, batch)
    t_single, t_ensemble = [], []
    for _ in range(repeats):
        t_single.append(_seconds(single, inputs, batch))
        t_ensemble.append(_seconds(ensemble, inputs, batch))
    ratio = statistics.median(e / s for s, e in zip(t_single, t_ensemble))
    return len(inputs) / statistics.median(t_single), len(inputs) / statistics.median(t_ensemble), ratio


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
    print(f"{len(inputs)} 7-Scenes frames 640x480, {args.threads} torch thread(s), device {args.device}, "
          f"median of {args.repeats} runs")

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
        label_inputs = [TaggerInput(i.image, rng.integers(0, 201, size=(480, 640)).astype(np.uint16), i.path) for i in inputs]
        labels_rate = images_per_second(labels_tagger, label_inputs, 8, args.repeats)

    print()
    print("| tagger | batch | single pass img/s | crop ensemble img/s | ensemble cost (x one pass) |")
    print("| --- | --- | --- | --- | --- |")
    for batch, single, ensemble, cost in rows:
        print(f"| efficientnet-lite0 (full + 2x2 grid) | {batch} | {single:.2f} | {ensemble:.2f} | {cost:.2f} |")
    print(f"| labels (640x480, 200 ids) | 8 | {labels_rate:.1f} | | |")
    worst = max(cost for *_, cost in rows)
    print(f"\nensemble cost at most {worst:.2f}x one pass ({'within' if worst <= 3.2 else 'OVER'} the 3.2x budget)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
