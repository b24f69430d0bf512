"""Benchmark: keyframes cost nothing (issue 18 part 1).

Maps with keyframes (``tagmap.keyframes``, the pipeline's default rule) against all-frame maps
of the same scenes, built by the evaluation's map builder (``tagmap.evaluation.mapping``: the
labels tagger with the crop ensemble and the depth filter, room tags inferred from objects, the
default localization), scored with the authors' protocol (objects, P and R at 0.5 m and 1 m;
distances pooled per class over a set's scenes, then averaged over classes):

- procedural apartments (4 rooms): the fidelity walk (80 frames, sparse: little to drop) and
  the same rooms walked densely (``--dense`` frames, default 320: video-like, much to drop);
  design seeds 0-4, held-back seeds 20-23 (never looked at while choosing the rule);
- ScanNet scene0000_00, simulated views: walk A (design) and walk B (held back).

Then ``ask --no-llm`` (the offline baseline) on every request of ``data/paper_queries.tsv`` and
``data/household_queries.tsv`` against both maps of each apartment: the goal tags must be the
same. Prints one line per set (frames, keyframes, P/R of both maps and the differences; target
|difference| <= 0.02), beside a map of as many evenly spaced frames (how much any thinning to that
count moves the figures: the metric's own noise), and the ask comparison.

    .venv/bin/python benchmarks/bench_keyframes.py [--sets design,heldout] [--quick] [--dense 320]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

SEEDS = {"design": [0, 1, 2, 3, 4], "heldout": [20, 21, 22, 23]}
WALKS = {"design": ("scannet0000_walkA", dict(spacing_m=1.0, n_yaws=8, pitch_deg=-20.0)),
         "heldout": ("scannet0000_walkB", dict(spacing_m=0.8, n_yaws=6, pitch_deg=-12.0))}  # fmt: skip
MAP = {"crop_ensemble": True, "depth_filter": True, "room_inference": True, "hide_rooms": True}  # bench_fidelity's
THRESHOLDS = ("0.5", "1.0")


def scenes(set_name: str, root: Path, dense: int, quick: bool) -> list[tuple[str, Path]]:
    """(group, scene folder) of a set, generated on first use."""
    from bench_fidelity import SCANNET_PREFIX

    from tagmap.evaluation.simulate import simulate_views
    from tagmap.scenes.procedural import generate_scene

    out = []
    seeds = SEEDS[set_name][:1] if quick else SEEDS[set_name]
    for seed in seeds:
        for frames, group in ((80, "apartments, 80 frames"), (dense, f"apartments, {dense} frames (dense)")):
            d = root / f"apt_s{seed}_r4_f{frames}"
            if not (d / "cameras.json").is_file():
                generate_scene(d, seed=seed, n_rooms=4, n_frames=frames, width=320, height=240, progress=False)
            out.append((group, d))
    name, kw = WALKS[set_name]
    d = root / name
    if not quick:
        if not (d / "cameras.json").is_file():
            simulate_views(SCANNET_PREFIX, d, scale=0.25, progress=False, **kw)
        out.append(("ScanNet simulated walk", d))
    return out


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np

    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.mapping import build_evaluation_map, keyframes_of, load_frames, map_options
    from tagmap.evaluation.metrics import pool, precision_recall, thresholds_for
    from tagmap.evaluation.protocol import get_protocol
    from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for
    from tagmap.localization import LocalizationOptions

    ap = argparse.ArgumentParser(prog="bench_keyframes", description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="design,heldout", help="design, heldout or both (comma-separated)")
    ap.add_argument("--dense", type=int, default=320, help="frames of the dense apartment walks")
    ap.add_argument("--quick", action="store_true", help="one apartment per set, no ScanNet walk")
    ap.add_argument("--no-ask", action="store_true", help="skip the ask --no-llm comparison")
    ap.add_argument("--scenes", default=str(REPO / "bench_out" / "keyframes" / "scenes"))
    args = ap.parse_args(argv)
    root = Path(args.scenes)
    root.mkdir(parents=True, exist_ok=True)
    params = LocalizationOptions()
    protocol = get_protocol("authors")
    print(f"# load: {os.getloadavg()[0]:.1f} {os.getloadavg()[1]:.1f} {os.getloadavg()[2]:.1f}; authors' protocol, "
          "objects, default localization; P/R at 0.5 m / 1 m", flush=True)  # fmt: skip
    print(f"{'set':<8} {'scenes':<34} {'frames':>7} {'keyfr.':>7}  {'all frames P/R':<24} {'keyframes P/R':<24} "
          f"max |diff|   {'evenly spaced, same count':<24} max |diff|")  # fmt: skip
    asks: dict[str, list[tuple[str, str, str | None, str | None]]] = {}
    for set_name in args.sets.split(","):
        groups: dict[str, dict] = {}
        for group, d in scenes(set_name, root, args.dense, args.quick):
            t0 = time.perf_counter()
            frames = load_frames(d)
            gt = load_ground_truth(d)
            graph = grid_graph_for(gt, "authors")
            g = groups.setdefault(group, {"frames": 0, "keyframes": 0, "off": [], "on": [], "stride": []})
            n_key = len(keyframes_of(frames, map_options(MAP)[0].keyframes))
            g["frames"] += len(frames)
            g["keyframes"] += n_key
            # the same number of frames, evenly spaced: how much any thinning moves the figures
            spaced = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, n_key).round().astype(int)]
            for side, kf, subset in (("off", False, frames), ("on", True, frames), ("stride", False, spaced)):
                with tempfile.TemporaryDirectory() as tmp:
                    map_dir = Path(tmp) / "map"
                    options, inputs = map_options(MAP, keyframes=kf)
                    _, props = build_evaluation_map(d, map_dir, options, params, frames=subset, scene=inputs)
                    ev = evaluate_scene(gt, props, "objects", graph=graph, protocol="authors")
                    g[side].append(ev.per_class)
                    if not args.no_ask and group.startswith("apartments") and side != "stride":
                        asks.setdefault(f"{set_name} {group}", []).extend(_asks(map_dir, d.name, kf))
            print(f"#   {set_name} {d.name}: {len(frames)} frames, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        for group, g in groups.items():
            pr = {}
            for side in ("off", "on", "stride"):
                res = precision_recall(pool(g[side]), thresholds_for("objects"), protocol.threshold_comparison)
                pr[side] = [res[m][t]["mean"] for m in ("precision", "recall") for t in THRESHOLDS]
            diff = max(abs(a - b) for a, b in zip(pr["off"], pr["on"], strict=True))
            noise = max(abs(a - b) for a, b in zip(pr["off"], pr["stride"], strict=True))
            fmt = lambda v: f"{v[0]:.2f} {v[1]:.2f} / {v[2]:.2f} {v[3]:.2f}"  # noqa: E731
            share = f"{100 * g['keyframes'] / max(g['frames'], 1):.0f} %"
            print(f"{set_name:<8} {group:<34} {g['frames']:>7} {share:>7}  {fmt(pr['off']):<24} {fmt(pr['on']):<24} "
                  f"{diff:.3f}   {fmt(pr['stride']):<24} {noise:.3f}", flush=True)  # fmt: skip
    if asks:
        print("\nask --no-llm, paper's 25 + household 25 requests: goal tag with keyframes vs all frames")
        for key, rows in asks.items():
            by = {}
            for scene, query, tag, side in rows:
                by.setdefault((scene, query), {})[side] = tag
            same = sum(1 for v in by.values() if v.get("on") == v.get("off"))
            diffs = [(s, q, v.get("off"), v.get("on")) for (s, q), v in by.items() if v.get("on") != v.get("off")]
            print(f"  {key}: {same}/{len(by)} the same" + "".join(f"\n    {d}" for d in diffs[:10]))
    return 0


def _asks(map_dir: Path, scene: str, keyframes: bool) -> list[tuple[str, str, str | None, str]]:
    from tagmap.llm import api
    from tagmap.llm.queries import HOUSEHOLD_QUERIES, PAPER_QUERIES, read_queries

    tools = api.open_tools(map_dir)
    rows = []
    for q in read_queries(PAPER_QUERIES) + read_queries(HOUSEHOLD_QUERIES):
        result = api.ask(map_dir, q["query"], no_llm=True, tools=tools, transcript=False)
        goal = result.get("goal")
        rows.append((scene, q["query"], goal.get("tag") if goal else None, "on" if keyframes else "off"))
    return rows


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
