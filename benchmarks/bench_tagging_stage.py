"""Benchmark: the tagging stage against the default model's own forward time (issue 12).

On the 200 7-Scenes frames (``shared/data/7scenes_redkitchen_tsdf_subset``), the default tagger
(EfficientNet-Lite0, 1 + 2x2 views per input) inside the crop ensemble (full frame + 5 % + 10 %
crops: 15 views of 224 px per frame, 8 frames = 120 views per forward pass):

- **floor**: the model's forward passes alone (``model(x)`` under ``inference_mode``) on the very
  input tensors the stage feeds it, prepared beforehand: what the stage cannot beat;
- **stage**: ``tagmap.stages.tagging.tag_in_chunks`` as the pipeline runs it (chunk files, decoding from JPEG, crops,
  resizing, normalising, forward, post-processing), with the reader thread that prepares batch
  k+1 while batch k runs (``prefetch``) and without it (``sequential``);
- **main**: today's main branch (its source from ``git archive``), run the same way in a
  subprocess, for the before figure and to check that the tags are identical.

Printed per torch thread count: wall and CPU seconds, img/s, the ratio stage / floor (target
<= 1.2), medians over ``--runs`` (the three are interleaved run by run so that machine load hits
them alike); then whether every configuration gave the same rows (tags and confidences).

    .venv/bin/python benchmarks/bench_tagging_stage.py [--quick] [--frames 200] [--runs 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", ROOT.parent / "shared" / "data"))
FRAMES = SHARED / "7scenes_redkitchen_tsdf_subset" / "frames"

# run inside the subprocess that imports main's tagmap (its tag_in_chunks, tagger and crop ensemble)
_MAIN_SCRIPT = r"""
import json, sys, tempfile, time
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(int(sys.argv[2]))
from tagmap.stages.tagging import TagItem, tag_in_chunks
from tagmap.filters import CropEnsemble
from tagmap.imaging import load_rgb
from tagmap.taggers import create_tagger
from tagmap.taggers.base import TaggerInput
paths = json.loads(sys.argv[3])
assert create_tagger.__module__.startswith("tagmap") and __import__("tagmap").__file__.startswith(sys.argv[1])
engine = CropEnsemble(create_tagger("efficientnet-lite0"), (0.05, 0.10))
items = [TagItem(p.rsplit("/", 1)[-1], p) for p in paths]
load = lambda it: TaggerInput(image=load_rgb(it.image_path), path=it.image_path)
with tempfile.TemporaryDirectory() as d:
    t0, c0 = time.perf_counter(), time.process_time()
    rows = tag_in_chunks(items, engine.tag_batch, load, d, 8)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"wall": wall, "cpu": cpu, "rows": rows}))
"""


def main_source(dest: Path) -> Path | None:
    """main's tree (``git archive main``) under ``dest``, or None when there is no main branch."""
    try:
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", "main"], check=True, capture_output=True).stdout
    except (subprocess.CalledProcessError, FileNotFoundError):
        return None
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="48 frames, 1 run")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", default="2", help="torch thread counts to measure, e.g. 1,2")
    ap.add_argument("--no-main", action="store_true", help="skip main's code (the before figure)")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.runs = 48, 1
    import torch

    from tagmap.filters import CropEnsemble
    from tagmap.imaging import load_rgb
    from tagmap.stages.tagging import TagItem, tag_in_chunks
    from tagmap.taggers import create_tagger
    from tagmap.taggers.base import TaggerInput

    paths = sorted(FRAMES.glob("frame-*.color.jpg"))[: args.frames]
    if not paths:
        print(f"no frames under {FRAMES}", file=sys.stderr)
        return 1
    items = [TagItem(p.name, str(p)) for p in paths]

    def load(it: TagItem) -> TaggerInput:
        return TaggerInput(image=load_rgb(it.image_path), path=it.image_path)

    engine = CropEnsemble(create_tagger("efficientnet-lite0"), (0.05, 0.10))
    model = engine.tagger.model
    print(
        f"# {len(paths)} frames 640x480, batch 8 frames = {8 * 15} views of 224 px per forward; "
        f"{args.runs} runs, medians, interleaved; cores {len(os.sched_getaffinity(0))}",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as scratch:
        src = None if args.no_main else main_source(Path(scratch))
        outputs: dict[str, list] = {}
        for threads in [int(t) for t in args.threads.split(",")]:
            torch.set_num_threads(threads)
            inputs = [
                x
                for k in range(0, len(items), 8)
                for _, passes in [engine.prepare_batch([load(it) for it in items[k : k + 8]])]
                for _, x in passes
            ]

            def floor(inputs: list = inputs) -> None:
                with torch.inference_mode():
                    for x in inputs:
                        model(torch.from_numpy(x).permute(0, 3, 1, 2))

            def stage(two_phase: bool) -> list:
                with tempfile.TemporaryDirectory() as d:
                    if two_phase:
                        return tag_in_chunks(
                            items, engine.tag_batch, load, d, 8, prepare=engine.prepare_batch,
                            run_prepared=engine.run_prepared,
                        )  # fmt: skip
                    return tag_in_chunks(items, engine.tag_batch, load, d, 8)

            def on_main(threads: int = threads) -> tuple[float, float, list]:
                env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
                cmd = [sys.executable, "-c", _MAIN_SCRIPT, str(src), str(threads), json.dumps([str(p) for p in paths])]
                out = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout)
                return out["wall"], out["cpu"], [tuple(r) for r in out["rows"]]

            floor()  # warm-up
            res: dict[str, list] = {"floor": [], "prefetch": [], "sequential": [], "main": []}
            for _ in range(args.runs):
                for name in res:
                    if name == "main":
                        if src is None:
                            continue
                        wall, cpu, rows = on_main()
                        outputs[f"main/{threads}"] = rows
                        res[name].append((wall, cpu))
                        continue
                    t0, c0 = time.perf_counter(), time.process_time()
                    rows = floor() if name == "floor" else stage(name == "prefetch")
                    res[name].append((time.perf_counter() - t0, time.process_time() - c0))
                    if rows is not None:
                        outputs[f"{name}/{threads}"] = [tuple(r) for r in rows]
            fl = float(np.median([w for w, _ in res["floor"]]))
            print(f"torch threads {threads}:")
            print(f"  {'what':<34} {'wall_s':>8} {'cpu_s':>8} {'img/s':>7} {'x floor':>8}")
            for name, vals in res.items():
                if not vals:
                    continue
                wall = float(np.median([w for w, _ in vals]))
                cpu = float(np.median([c for _, c in vals]))
                label = {
                    "floor": "floor: model forward only",
                    "prefetch": "stage, reader thread (this branch)",
                    "sequential": "stage, sequential",
                    "main": "stage on main (before)",
                }[name]
                print(f"  {label:<34} {wall:>8.1f} {cpu:>8.1f} {len(paths) / wall:>7.2f} {wall / fl:>8.2f}", flush=True)
    ref_key = next(iter(outputs))
    same = {k: v == outputs[ref_key] for k, v in outputs.items()}
    print(f"# identical rows (tags and confidences) across {sorted(outputs)}: {all(same.values())}")
    if not all(same.values()):
        print(f"# differing: {[k for k, v in same.items() if not v]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
