"""Throughput of the RAM / RAM++ taggers at the tiny reference configuration on CPU.

Images per second through ``tag_batch`` (preprocessing + forward + thresholds) at batch 1 and 8,
and of the model alone (``forward_logits`` on preprocessed tensors),
one torch thread, on the four reference photos of shared/data/ram-reference repeated. The median
of several timed repetitions is reported, after one warm-up. Run:

    .venv/bin/python benchmarks/bench_ram.py [--repeats 7] [--images 16]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from tagmap.taggers.base import TaggerInput
from tagmap.taggers.ram import RamPlusTagger, RamTagger

REFERENCE = (
    Path(os.environ.get("TAGMAP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    / "ram-reference"
)


def images_per_second(tagger, inputs: list[TaggerInput], repeats: int) -> float:
    """Median images/s over ``repeats`` runs of ``tag_batch`` on ``inputs`` (after one warm-up run)."""
    tagger.tag_batch(inputs)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        tagger.tag_batch(inputs)
        rates.append(len(inputs) / (time.perf_counter() - start))
    return statistics.median(rates)


def forward_images_per_second(tagger, inputs: list[TaggerInput], repeats: int) -> float:
    """Median images/s of the model alone (``forward_logits`` on preprocessed batches)."""
    batches = [tagger.preprocess(inputs[i : i + tagger.batch_size]) for i in range(0, len(inputs), tagger.batch_size)]
    for batch in batches:
        tagger.forward_logits(batch)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for batch in batches:
            tagger.forward_logits(batch)
        rates.append(len(inputs) / (time.perf_counter() - start))
    return statistics.median(rates)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--images", type=int, default=16, help="images per timed run (multiple of 8)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="3 repeats of 8 images (benchmarks/run_all.py --quick)")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.images = 3, 8
    torch.set_num_threads(args.threads)

    rows = []
    for cls, stem in ((RamTagger, "tiny_ram"), (RamPlusTagger, "tiny_ram_plus")):
        reference = np.load(REFERENCE / f"{stem}_io.npz")
        photos = [reference[f"image_{i}"] for i in range(4)]
        inputs = [TaggerInput(image=photos[i % 4], path=f"photo{i % 4}") for i in range(args.images)]
        for batch_size in (1, 8):
            tagger = cls(
                checkpoint=REFERENCE / f"{stem}.pth",
                model_config=REFERENCE / f"{stem}_config.json",
                batch_size=batch_size,
            )
            rows.append(
                (
                    cls.name,
                    tagger.image_size,
                    len(tagger.tags),
                    batch_size,
                    images_per_second(tagger, inputs, args.repeats),
                    forward_images_per_second(tagger, inputs, args.repeats),
                )
            )

    print(
        f"RAM tiny configuration, CPU, {args.threads} thread(s), median of {args.repeats} runs of {args.images} images"
    )
    print(f"{'tagger':<9} {'size':>4} {'tags':>4} {'batch':>5} {'images/s':>9} {'model-only/s':>12}")
    for name, size, tags, batch_size, rate, model_rate in rows:
        print(f"{name:<9} {size:>4} {tags:>4} {batch_size:>5} {rate:>9.1f} {model_rate:>12.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
