"""Benchmark: the paper's evaluation with noise-free label tags, under both scoring protocols.

- 5 seeded procedural apartments (4 rooms, 80 frames at 320x240 by default): object and region
  tables, distances pooled per class over the 5 scenes, then averaged over classes;
- ScanNet scene0000_00 (mmdet3d sample in ../shared/data), views simulated through its labelled
  vertices (`tagmap simulate-views`) plus its 3 real posed images: the object table (ScanNet has
  no room labels).

Each table is scored under ``--protocol authors`` (the authors' evaluation code, the default for
tables compared with the paper) and ``tagmap`` (this project's earlier protocol), side by side,
against the paper's Tag Map row with RAM on Matterport3D. The ablation then changes one protocol
difference at a time, both ways (authors with one of tagmap's choices, tagmap with one of the
authors'), plus the open ``<`` / ``<=`` threshold question, so each difference's effect is
measured alone. Maps are built without Luigi (``tagmap.evaluation.mapping``): labels tagger with
crop ensemble, depth filter on, far = p80 of depth, paper localization parameters. ``--quick``:
2 apartments of 2 rooms, 24 frames, ScanNet at a coarse walk, no ablation.
Writes ``bench_out/eval/`` (``<protocol>/<table>/report.{json,md}``, ``ablation.json``,
``ablation.md``, ``summary.json``).

    .venv/bin/python benchmarks/bench_eval.py [--quick] [--no-ablation] [--out DIR]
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
TABLES = (("procedural", "objects"), ("procedural", "regions"), ("scannet", "objects"))


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.mapping import build_evaluation_map, map_options
    from tagmap.evaluation.metrics import pool
    from tagmap.evaluation.protocol import AUTHORS, TAGMAP, ablation_variants
    from tagmap.evaluation.report import PAPER_ROW_NAME, PAPER_TAG_MAP, build_report, markdown_table, write_report
    from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for
    from tagmap.evaluation.simulate import simulate_views
    from tagmap.localization import LocalizationOptions
    from tagmap.scenes.procedural import generate_scene

    ap = argparse.ArgumentParser(prog="bench_eval")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-ablation", action="store_true")
    ap.add_argument("--out", default=str(REPO / "bench_out" / "eval"))
    ap.add_argument("--scenes", type=int, default=None)
    args = ap.parse_args(argv or [])
    out = Path(args.out)
    n_scenes = args.scenes or (2 if args.quick else 5)
    rooms, frames, w, h = (2, 24, 160, 120) if args.quick else (4, 80, 320, 240)
    # the paper's algorithm (its preset; no inferred room tags): the tables compare protocols on it
    options, _ = map_options(crop_ensemble=True, depth_filter=True, room_inference=False)
    paper = LocalizationOptions.preset("paper")
    timings: dict = {}

    # maps: (dataset, ground truth, proposals, info) per scene
    scenes = []
    for seed in range(n_scenes):
        t0 = time.perf_counter()
        d = out / "scenes" / f"apartment_seed{seed}"
        if not (d / "cameras.json").is_file():
            generate_scene(d, seed=seed, n_rooms=rooms, n_frames=frames, width=w, height=h, progress=False)
        t1 = time.perf_counter()
        tm, proposals = build_evaluation_map(d, out / "maps" / d.name, options, paper)
        t2 = time.perf_counter()
        info = {
            "name": d.name,
            "frames": len(tm.viewpoints),
            "kept": int(tm.viewpoints.kept.sum()),
            "tags": len(tm),
            "proposals": proposals.num_rows,
        }
        scenes.append(("procedural", load_ground_truth(d), proposals, info))
        timings[d.name] = {"generate_s": t1 - t0, "map_s": t2 - t1}
        print(f"{d.name}: {info} ({t1 - t0:.0f} s generate, {t2 - t1:.0f} s map)", file=sys.stderr)
    t0 = time.perf_counter()
    sim = out / "scenes" / "scannet_scene0000_00_sim"
    if not (sim / "cameras.json").is_file():
        simulate_views(SCANNET_PREFIX, sim, spacing_m=1.5 if args.quick else 1.0, n_yaws=8, scale=0.25, progress=False)
    t1 = time.perf_counter()
    tm, proposals = build_evaluation_map(sim, out / "maps" / sim.name, options, paper)
    t2 = time.perf_counter()
    info = {
        "name": sim.name,
        "frames": len(tm.viewpoints),
        "kept": int(tm.viewpoints.kept.sum()),
        "tags": len(tm),
        "proposals": proposals.num_rows,
    }
    scenes.append(("scannet", load_ground_truth(sim), proposals, info))
    timings[sim.name] = {"simulate_s": t1 - t0, "map_s": t2 - t1}

    def score(protocol) -> dict[tuple[str, str], dict]:
        """Reports per table for one protocol (grid graphs cached per grid constants)."""
        per_table: dict[tuple[str, str], list] = {t: [] for t in TABLES}
        infos: dict[tuple[str, str], list] = {t: [] for t in TABLES}
        for dataset, gt, props, inf in scenes:
            t_graph = time.perf_counter()
            graph = grid_graph_for(gt, protocol)
            t_eval = time.perf_counter()
            for kind in ("objects", "regions"):
                if (dataset, kind) in per_table and gt.of_kind(kind):
                    ev = evaluate_scene(gt, props, kind, graph=graph, protocol=protocol)
                    per_table[(dataset, kind)].append(ev.per_class)
                    infos[(dataset, kind)].append({**inf, "grid_nodes": ev.graph_nodes, "grid_edges": ev.graph_edges})
            timings.setdefault("evaluate", {}).setdefault(protocol.name, {})[inf["name"]] = {
                "graph_s": t_eval - t_graph,
                "score_s": time.perf_counter() - t_eval,
            }
        return {
            t: build_report(pool(per_table[t]), t[1], scenes=infos[t], protocol=protocol)
            for t in TABLES
            if per_table[t]
        }

    reports = {}
    for protocol in (AUTHORS, TAGMAP):
        reports[protocol.name] = score(protocol)
        for (dataset, kind), rep in reports[protocol.name].items():
            label = f"{n_scenes} apartments" if dataset == "procedural" else "ScanNet scene0000_00 simulated"
            write_report(
                out / protocol.name / f"{dataset}_{kind}", rep, f"Tag Map, labels ({label}), protocol {protocol.name}"
            )

    text = []
    for kind in ("objects", "regions"):
        paper = {m: {t: {"mean": v} for t, v in PAPER_TAG_MAP[kind][m].items()} for m in ("precision", "recall")}
        rows = []
        for dataset in ("procedural", "scannet"):
            for name in ("authors", "tagmap"):
                if (dataset, kind) in reports[name]:
                    label = (
                        f"procedural ({n_scenes} apartments)"
                        if dataset == "procedural"
                        else "ScanNet scene0000_00 sim."
                    )
                    rows.append((f"{label}, protocol {name}", reports[name][(dataset, kind)]))
        rows.append((PAPER_ROW_NAME, paper))
        text.append(f"\n{kind}\n" + markdown_table(rows, kind))
    print("".join(text))

    ablation = {}
    if not (args.quick or args.no_ablation):
        variants = [("authors", AUTHORS)] + ablation_variants(AUTHORS, TAGMAP)[1:]
        variants.append(("threshold comparison (<=)", AUTHORS.with_options(threshold_comparison="<=")))
        # readings of the inside test other than the authors' config, and the lattice's phase
        variants.append(
            (
                "inside test as issue 13 read it (k=5, share > 20 %, mean distance <= 1 m)",
                AUTHORS.with_options(inside_k=5, inside_min_fraction=0.2, inside_max_mean_distance_m=1.0),
            )
        )
        variants.append(
            (
                "inside test as the paper words it (mean dot > 0)",
                AUTHORS.with_options(inside_rule="mean_dot", inside_min_mean_dot_m=0.0),
            )
        )
        for pad in (0.0, 0.2, 0.3, 0.4):
            variants.append(
                (f"lattice shifted: outer pad {pad:g} m (authors 0.1)", AUTHORS.with_options(lattice_outer_pad_m=pad))
            )
        variants.append(("tagmap", TAGMAP))
        variants += [(f"tagmap, {title}", p) for title, p in ablation_variants(TAGMAP, AUTHORS)[1:]]
        variants.append(("tagmap, threshold comparison (<=)", TAGMAP.with_options(threshold_comparison="<=")))
        for title, protocol in variants:
            print(f"ablation: {title}", file=sys.stderr)
            reps = reports.get(protocol.name) or score(protocol)
            ablation[title] = {
                "protocol": protocol.to_dict(),
                **{
                    f"{d}_{k}": {m: {t: v["mean"] for t, v in r[m].items()} for m in ("precision", "recall")}
                    for (d, k), r in reps.items()
                },
            }
        out.mkdir(parents=True, exist_ok=True)
        (out / "ablation.json").write_text(json.dumps(ablation, indent=2) + "\n")
        (out / "ablation.md").write_text(ablation_markdown(ablation))
        print(ablation_markdown(ablation))

    summary = {
        f"{name}/{d}_{k}": {
            "precision@0.5": r["precision"]["0.5"]["mean"],
            "recall@0.5": r["recall"]["0.5"]["mean"],
            "precision@1.0": r["precision"]["1.0"]["mean"],
            "recall@1.0": r["recall"]["1.0"]["mean"],
            "skipped_proposals": r["skipped_proposals"],
            "skipped_labels": r["skipped_labels"],
            "classes": r["counts"]["classes"],
            "proposals": r["counts"]["proposals"],
            "instances": r["counts"]["instances"],
        }
        for name, reps in reports.items()
        for (d, k), r in reps.items()
    }
    summary["timings_s"] = timings
    summary["config"] = {
        "apartments": n_scenes,
        "rooms": rooms,
        "frames": frames,
        "size": [w, h],
        "map_options": options.to_dict(),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "timings_s"}, indent=1))
    return 0


def ablation_markdown(ablation: dict) -> str:
    """One table per evaluated table: P and R at each threshold per variant."""

    def fmt(v):
        return "-" if v is None else f"{v:.2f}"

    text = ["# Protocol ablation: one difference at a time\n"]
    for table in ("scannet_objects", "procedural_objects", "procedural_regions"):
        rows = [(title, a[table]) for title, a in ablation.items() if table in a]
        if not rows:
            continue
        ts = list(rows[0][1]["precision"])
        text.append(
            f"\n## {table}\n\n| variant | "
            + " | ".join(f"P@{t}" for t in ts)
            + " | "
            + " | ".join(f"R@{t}" for t in ts)
            + " |\n|"
            + "---|" * (1 + 2 * len(ts))
            + "\n"
        )
        for title, r in rows:
            text.append(
                f"| {title} | "
                + " | ".join(fmt(r["precision"][t]) for t in ts)
                + " | "
                + " | ".join(fmt(r["recall"][t]) for t in ts)
                + " |\n"
            )
    return "".join(text)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
