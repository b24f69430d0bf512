"""Benchmark: the paper's evaluation with noise-free label tags.

- 5 seeded procedural apartments (4 rooms, 80 frames at 320x240 by default): object and region
  tables, distances pooled per class over the 5 scenes, then averaged over classes;
- ScanNet scene0000_00 (mmdet3d sample in ../shared/data), views simulated through its labelled
  vertices (`tagmap simulate-views`) plus its 3 real posed images: the object table (ScanNet has
  no room labels).

Both against the paper's Tag Map row with RAM on Matterport3D (objects P 0.46 / R 0.65 at 1 m;
regions P 0.50 / R 0.22 at 1 m). Maps are built without Luigi (``tagmap.evaluation.mapping``):
labels tagger with crop ensemble, depth filter on, far = p80 of depth, paper localization
parameters. ``--quick``: 2 apartments of 2 rooms, 24 frames, ScanNet at a coarse walk.
Writes ``bench_out/eval/`` (report.json / report.md per table, summary.json).

    .venv/bin/python benchmarks/bench_eval.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
SCANNET_PREFIX = SHARED / "scannet_scene0000_00_mmdet3d" / "instance_data" / "scene0000_00"


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.mapping import MapOptions, build_map
    from tagmap.evaluation.metrics import pool
    from tagmap.evaluation.report import build_report, markdown_table, PAPER_ROW_NAME, PAPER_TAG_MAP, write_report
    from tagmap.evaluation.scene_eval import evaluate_scene
    from tagmap.evaluation.simulate import simulate_views
    from tagmap.scenes.procedural import generate_scene

    ap = argparse.ArgumentParser(prog="bench_eval")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(REPO / "bench_out" / "eval"))
    ap.add_argument("--scenes", type=int, default=None)
    args = ap.parse_args(argv or [])
    out = Path(args.out)
    n_scenes = args.scenes or (2 if args.quick else 5)
    rooms, frames, w, h = (2, 24, 160, 120) if args.quick else (4, 80, 320, 240)
    options = MapOptions(crop_ensemble=True, depth_filter=True)
    timings = {}

    per_scene = {"objects": [], "regions": []}
    scene_info = []
    for seed in range(n_scenes):
        t0 = time.perf_counter()
        d = out / "scenes" / f"apartment_seed{seed}"
        if not (d / "cameras.json").is_file():
            generate_scene(d, seed=seed, n_rooms=rooms, n_frames=frames, width=w, height=h, progress=False)
        t1 = time.perf_counter()
        tm, proposals = build_map(d, out / "maps" / d.name, options)
        t2 = time.perf_counter()
        gt = load_ground_truth(d)
        for kind in per_scene:
            ev = evaluate_scene(gt, proposals, kind)
            per_scene[kind].append(ev.per_class)
        t3 = time.perf_counter()
        scene_info.append({"name": d.name, "frames": len(tm.viewpoints), "kept": int(tm.viewpoints.kept.sum()),
                           "tags": len(tm), "proposals": proposals.num_rows, "grid_nodes": ev.graph_nodes})
        timings[d.name] = {"generate_s": t1 - t0, "map_s": t2 - t1, "evaluate_s": t3 - t2}
        print(f"{d.name}: {scene_info[-1]} ({t1 - t0:.0f} s generate, {t2 - t1:.0f} s map, {t3 - t2:.0f} s evaluate)",
              file=sys.stderr)

    reports = {}
    for kind in per_scene:
        reports[f"procedural_{kind}"] = build_report(pool(per_scene[kind]), kind, scenes=scene_info)
        write_report(out / f"procedural_{kind}", reports[f"procedural_{kind}"], f"Tag Map, labels ({n_scenes} apartments)")

    t0 = time.perf_counter()
    sim = out / "scenes" / "scannet_scene0000_00_sim"
    if not (sim / "cameras.json").is_file():
        simulate_views(SCANNET_PREFIX, sim, spacing_m=1.5 if args.quick else 1.0, n_yaws=8, scale=0.25, progress=False)
    t1 = time.perf_counter()
    tm, proposals = build_map(sim, out / "maps" / sim.name, options)
    t2 = time.perf_counter()
    gt = load_ground_truth(sim)
    ev = evaluate_scene(gt, proposals, "objects")
    t3 = time.perf_counter()
    timings[sim.name] = {"simulate_s": t1 - t0, "map_s": t2 - t1, "evaluate_s": t3 - t2}
    info = {"name": sim.name, "frames": len(tm.viewpoints), "kept": int(tm.viewpoints.kept.sum()), "tags": len(tm),
            "proposals": proposals.num_rows, "grid_nodes": ev.graph_nodes}
    reports["scannet_objects"] = build_report(ev.per_class, "objects", scenes=[info])
    write_report(out / "scannet_objects", reports["scannet_objects"], "Tag Map, labels (ScanNet scene0000_00 simulated)")

    for kind in ("objects", "regions"):
        paper = {m: {t: {"mean": v} for t, v in PAPER_TAG_MAP[kind][m].items()} for m in ("precision", "recall")}
        rows = [(f"procedural ({n_scenes} apartments, labels)", reports[f"procedural_{kind}"])]
        if kind == "objects":
            rows.append(("ScanNet scene0000_00 simulated (labels)", reports["scannet_objects"]))
        rows.append((PAPER_ROW_NAME, paper))
        print(f"\n{kind}\n" + markdown_table(rows, kind))
    summary = {
        name: {"precision@1.0": r["precision"]["1.0"]["mean"], "recall@1.0": r["recall"]["1.0"]["mean"],
               "skipped_proposals": r["skipped_proposals"], "skipped_labels": r["skipped_labels"],
               "classes": r["counts"]["classes"], "proposals": r["counts"]["proposals"],
               "instances": r["counts"]["instances"]}
        for name, r in reports.items()
    }
    summary["timings_s"] = timings
    summary["config"] = {"apartments": n_scenes, "rooms": rooms, "frames": frames, "size": [w, h],
                         "map_options": options.to_dict()}
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "timings_s"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
