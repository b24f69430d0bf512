"""Fidelity benchmark (issue 13 parts 2-3): localization options against the paper's algorithm.

Scenes (generated on first use under ``--scenes``):
- procedural apartments, labels tagger (crop ensemble + depth filter, as bench_eval):
  design seeds 0-4 (4 rooms, 80 frames) and 5-6 (6 rooms, 120 frames); held-back seeds 20-23
  (4 rooms) and 24-29 (6 rooms), kept for verification;
- ScanNet scene0000_00, simulated views: walk A (1 m grid, 8 headings, 20 deg down, the
  bench_eval walk; design) and walk B (0.8 m grid, 6 headings, 12 deg down; the same room along
  another walk: the only held-back ScanNet data in ../shared/data).

A variant = map options (the pipeline's, ``tagmap.evaluation.mapping.map_options``: depth holes,
surface grid, rooms hidden from the labels tagger and inferred from objects) + localization options
(``LocalizationOptions``: the defaults, or ``preset("paper")`` with changes). Every variant is
scored under both protocols (``authors``, ``tagmap``), objects (and regions on procedural scenes),
distances pooled per class over a set's scenes, then averaged over classes; also over
multi-instance classes (two or more instances in some scene of the set) and the others separately;
plus box quality (share of instances with a proposal of 3D IoU >= 0.25, median distance from an
instance's centre to its class's nearest proposal centre).

    .venv/bin/python benchmarks/bench_fidelity.py                      # design set, paper + default
    .venv/bin/python benchmarks/bench_fidelity.py --quick              # ScanNet walk A only
    .venv/bin/python benchmarks/bench_fidelity.py --sets design,heldout --all
    .venv/bin/python benchmarks/fidelity_report.py bench_out/fidelity/results docs/figures

Writes ``OUT/<variant>.json`` (default OUT: bench_out/fidelity/results) and prints one line per
variant (authors protocol: P@0.5/P@1 R@0.5/R@1 for objects, P@1/P@2 R@1/R@2 for regions).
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

PROCEDURAL = {
    "design": [(s, 4, 80) for s in range(5)] + [(s, 6, 120) for s in (5, 6)],
    "heldout": [(s, 4, 80) for s in range(20, 24)] + [(s, 6, 120) for s in range(24, 30)],
}
SCANNET = {
    "design": [("scannet0000_walkA", dict(spacing_m=1.0, n_yaws=8, pitch_deg=-20.0))],
    "heldout": [("scannet0000_walkB", dict(spacing_m=0.8, n_yaws=6, pitch_deg=-12.0))],
}
PROTOCOLS = ("authors", "tagmap")

# map options: the paper's maps keep the labels tagger's own room tags (it tags a room from its
# floor and walls); the defaults hide them and infer rooms from the objects (what a real tagger
# gives); every map stores the surface grid (16x7, the depth stage's default)
PAPER_MAP = {"crop_ensemble": True, "depth_filter": True, "room_inference": False}
INFERRED_MAP = {"crop_ensemble": True, "depth_filter": True, "room_inference": True, "hide_rooms": True}


def variants() -> dict[str, tuple[dict, str, dict]]:
    """name -> (map_options values, LocalizationOptions preset, LocalizationOptions overrides)."""
    v: dict[str, tuple[dict, str, dict]] = {
        "paper": (PAPER_MAP, "paper", {}),
        "eps_lt": (PAPER_MAP, "paper", {"dbscan_eps_rule": "<"}),
        "holes_count": ({**PAPER_MAP, "depth_holes": "count"}, "paper", {}),
        "valleys": (PAPER_MAP, "paper", {"dbscan_eps_rule": "<", "suppression": "peaks"}),
        "rooms_inferred_paper": (INFERRED_MAP, "paper", {}),
        "default": (INFERRED_MAP, "default", {}),
        "default_surface": (INFERRED_MAP, "default", {"voting": "surface"}),
        "default_ratio": (INFERRED_MAP, "default", {"score": "ratio"}),
        "default_margin0.25": (INFERRED_MAP, "default", {"box_margin_m": 0.25}),
        "surface": (PAPER_MAP, "paper", {"voting": "surface"}),
    }
    for fn in (0.3,):
        noise = {"false_negative_rate": fn, "false_positive_rate": 0.01}
        v[f"paper_noise_fn{fn:g}"] = ({**INFERRED_MAP, **noise}, "paper", {})
        v[f"default_noise_fn{fn:g}"] = ({**INFERRED_MAP, **noise}, "default", {})
    return v


def scene_list(sets: list[str], root: Path) -> list[tuple[str, str, Path]]:
    from tagmap.evaluation.simulate import simulate_views
    from tagmap.scenes.procedural import generate_scene

    out = []
    for set_name in sets:
        for seed, rooms, frames in PROCEDURAL[set_name]:
            d = root / f"apt_s{seed}_r{rooms}"
            if not (d / "cameras.json").is_file():
                generate_scene(d, seed=seed, n_rooms=rooms, n_frames=frames, width=320, height=240, progress=False)
            out.append((set_name, "procedural", d))
        for name, kw in SCANNET[set_name]:
            d = root / name
            if not (d / "cameras.json").is_file():
                simulate_views(SCANNET_PREFIX, d, scale=0.25, progress=False, **kw)
            out.append((set_name, "scannet", d))
    return out


def box_iou(a, b):
    """(n, m) 3D IoU of boxes [xmin, ymin, zmin, xmax, ymax, zmax]."""
    import numpy as np

    a, b = np.asarray(a, float).reshape(-1, 6), np.asarray(b, float).reshape(-1, 6)
    lo = np.maximum(a[:, None, :3], b[None, :, :3])
    hi = np.minimum(a[:, None, 3:], b[None, :, 3:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    va = np.prod(np.maximum(a[:, 3:] - a[:, :3], 1e-9), axis=1)
    vb = np.prod(np.maximum(b[:, 3:] - b[:, :3], 1e-9), axis=1)
    return inter / (va[:, None] + vb[None, :] - inter)


def box_quality(gt, proposals, kind: str) -> tuple[list[float], list[float]]:
    """Per ground-truth instance: the best 3D IoU of a proposal of its class (0 when none) and the
    distance from its centre to the nearest proposal centre of its class (inf when none)."""
    import numpy as np

    from tagmap.evaluation.scene_eval import proposal_boxes

    boxes = proposal_boxes(proposals)
    tags = proposals.column("tag").to_pylist() if proposals.num_rows else []
    best, centre = [], []
    labs = gt.of_kind(kind)
    for cls in sorted({lab.class_name for lab in labs}):
        cls_tags = gt.tags_for(cls)
        sel = [i for i, t in enumerate(tags) if t in cls_tags]
        g = np.array([lab.box for lab in labs if lab.class_name == cls])
        if not sel:
            best.extend([0.0] * len(g))
            centre.extend([float("inf")] * len(g))
            continue
        best.extend(box_iou(g, boxes[sel]).max(axis=1).tolist())
        gc, pc = (g[:, :3] + g[:, 3:]) / 2, (boxes[sel][:, :3] + boxes[sel][:, 3:]) / 2
        centre.extend(np.linalg.norm(gc[:, None] - pc[None], axis=2).min(axis=1).tolist())
    return best, centre


def summarize(per_class, kind, multi_classes, comparison) -> dict:
    import numpy as np

    from tagmap.evaluation.metrics import precision_recall, thresholds_for

    pr = precision_recall(per_class, thresholds_for(kind), comparison)
    out: dict = {"precision": {}, "recall": {}}
    for metric in ("precision", "recall"):
        for t, v in pr[metric].items():
            pc = v["per_class"]
            multi = [x for c, x in pc.items() if c in multi_classes and x is not None]
            single = [x for c, x in pc.items() if c not in multi_classes and x is not None]
            out[metric][str(float(t))] = {
                "mean": v["mean"],
                "multi": float(np.mean(multi)) if multi else None,
                "single": float(np.mean(single)) if single else None,
                "per_class": pc,
            }
    return out


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np

    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.mapping import load_frames, map_options, tag_frames
    from tagmap.evaluation.metrics import pool
    from tagmap.evaluation.protocol import get_protocol
    from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for
    from tagmap.localization import LocalizationOptions, localize_all

    ap = argparse.ArgumentParser(prog="bench_fidelity", description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="design", help="design, heldout or both (comma-separated)")
    ap.add_argument("--variants", default="paper,default", help="comma-separated names of variants()")
    ap.add_argument("--all", action="store_true", help="every variant of variants()")
    ap.add_argument("--datasets", default="procedural,scannet")
    ap.add_argument("--scenes", default=str(REPO / "bench_out" / "fidelity" / "scenes"))
    ap.add_argument("--out", default=str(REPO / "bench_out" / "fidelity" / "results"))
    ap.add_argument("--quick", action="store_true", help="ScanNet walk A only (run_all.py --quick)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sets, args.datasets = "design", "scannet"
    table = variants()
    names = list(table) if args.all else args.variants.split(",")
    unknown = [n for n in names if n not in table]
    if unknown:
        print(f"bench_fidelity: unknown variants {unknown}; known: {', '.join(table)}", file=sys.stderr)
        return 2
    datasets = set(args.datasets.split(","))
    scenes = [s for s in scene_list(args.sets.split(","), Path(args.scenes)) if s[1] in datasets]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    acc: dict[tuple, list] = {}
    quality: dict[tuple, list] = {}
    nprops: dict[tuple, int] = {}
    multi: dict[tuple, set] = {}
    t_loc: dict[str, list] = {}
    for set_name, dataset, d in scenes:
        t0 = time.perf_counter()
        frames = load_frames(d)
        gt = load_ground_truth(d)
        graphs = {p: grid_graph_for(gt, p) for p in PROTOCOLS}
        for kind in ("objects", "regions"):
            counts: dict[str, int] = {}
            for lab in gt.of_kind(kind):
                counts[lab.class_name] = counts.get(lab.class_name, 0) + 1
            multi.setdefault((set_name, dataset, kind), set()).update(c for c, n in counts.items() if n >= 2)
        maps: dict[str, object] = {}
        for name in names:
            mo, preset, lp = table[name]
            key = json.dumps(mo, sort_keys=True)
            if key not in maps:
                maps[key] = tag_frames(frames, d, *map_options(mo))
            tm = maps[key]
            params = LocalizationOptions.preset(preset, **lp)
            tl = time.perf_counter()
            props = localize_all(tm, params)
            t_loc.setdefault(name, []).append(time.perf_counter() - tl)
            for kind in ("objects", "regions"):
                if not gt.of_kind(kind):
                    continue
                k4 = (name, set_name, dataset, kind)
                best, centre = box_quality(gt, props, kind)
                quality.setdefault(k4, []).extend(best)
                quality.setdefault((*k4, "centre"), []).extend(centre)
                tags_kind = set().union(*(gt.tags_for(c) for c in gt.classes(kind)))
                nprops[k4] = nprops.get(k4, 0) + sum(1 for t in props.column("tag").to_pylist() if t in tags_kind)
                for p in PROTOCOLS:
                    ev = evaluate_scene(gt, props, kind, graph=graphs[p], protocol=p)
                    acc.setdefault((*k4, p), []).append(ev.per_class)
        print(f"{set_name} {d.name}: {len(frames)} frames, {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    for name in names:
        mo, preset, lp = table[name]
        result: dict = {"variant": name, "map_options": mo, "preset": preset, "overrides": lp, "tables": {}}
        result["localize_s_median"] = float(np.median(t_loc[name])) if t_loc.get(name) else None
        for (vn, set_name, dataset, kind, p), per_scene in acc.items():
            if vn != name:
                continue
            entry = result["tables"].setdefault(f"{dataset}/{set_name}/{kind}", {})
            k3 = (set_name, dataset, kind)
            entry[p] = summarize(pool(per_scene), kind, multi[k3], get_protocol(p).threshold_comparison)
            best = np.array(quality[(vn, *k3)])
            entry["quality"] = {
                "instances_hit_iou25": float(np.mean(best >= 0.25)) if len(best) else None,
                "median_centre_error_m": float(np.median(quality[(vn, *k3, "centre")])) if len(best) else None,
                "instances": len(best),
                "proposals": nprops[(vn, *k3)],
            }
            entry["multi_classes"] = sorted(multi[k3])
        (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")

        def f2(x):
            return "-" if x is None else f"{x:.2f}"

        line = []
        for key in sorted(result["tables"]):
            a, q = result["tables"][key]["authors"], result["tables"][key]["quality"]
            th = ("0.5", "1.0") if key.endswith("objects") else ("1.0", "2.0")
            line.append(
                f"{key}: P {f2(a['precision'][th[0]]['mean'])}/{f2(a['precision'][th[1]]['mean'])} "
                f"R {f2(a['recall'][th[0]]['mean'])}/{f2(a['recall'][th[1]]['mean'])} "
                f"[IoU25 {f2(q['instances_hit_iou25'])} c {f2(q['median_centre_error_m'])} m n {q['proposals']}]"
            )
        print(f"{name:22s} " + " | ".join(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
