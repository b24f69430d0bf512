"""Ablations of map construction on procedural scenes with the labels tagger (paper table 3,
appendix table 4 and figure 6).

Variants (each evaluated on every scene, distances pooled per class over scenes, then averaged
over classes, for objects and regions):

- ``full``: crop ensemble on, depth filter on (the paper's configuration), noise-free tags;
- ``w/o ensemble``, ``w/o depth``;
- label noise: false-positive / false-negative rates of the labels tagger's seeded noise model;
- ``top-K``: localize each tag from only its K most confident viewpoints
  (``LocalizationOptions.top_k``; the labels tagger's confidence is the instance's pixel share).

Frames are read once per scene and shared by all variants; the grid graph is built once per
scene. What the labels tagger cannot show, and a real tagger (RAM) would add, is listed in
``REAL_TAGGER_NOTES`` and written into the report.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagmap.evaluation.mapping import SceneInputs, build_evaluation_map, load_frames, map_options, options_record
from tagmap.evaluation.metrics import pool
from tagmap.evaluation.report import PAPER_TAG_MAP, build_report, markdown_table
from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for
from tagmap.localization import LocalizationOptions
from tagmap.stages.options import BuildOptions

REAL_TAGGER_NOTES = (
    "Label tags are exact: every tag is a true class of a visible instance, with the class's own name. A real "
    "tagger (RAM) adds (1) false positives - hallucinated and scene-level tags (e.g. 'floor', 'room', 'home') "
    "that spread proposals, which is where the crop ensemble earns its precision gain in the paper "
    "(0.45 vs 0.39 at 1 m); (2) false negatives on small, occluded or unusual objects, lowering recall; "
    "(3) vocabulary mismatch - synonyms and merged classes (sofa/couch, refrigerator/fridge, desk variants), "
    "handled only as far as the class-to-tag tables cover them; (4) calibrated-but-imperfect confidences, so "
    "top-K retrieval ranks by recognisability rather than by pixel share; (5) tagger choice (RAM vs RAM++), "
    "which has no analogue here; (6) sensitivity to viewing distance and blur, which the depth filter addresses."
)


# the paper's table 3 ablates the paper's algorithm: the pipeline's options (crop ensemble and
# depth filter on), the labels tagger, no inferred room tags; its localization preset
FULL = {"crop_ensemble": True, "depth_filter": True, "room_inference": False}


def _options(**changes) -> BuildOptions:
    return map_options({**FULL, **changes})[0]


@dataclass(frozen=True)
class Variant:
    name: str
    options: BuildOptions = field(default_factory=_options)
    params: LocalizationOptions = field(default_factory=lambda: LocalizationOptions.preset("paper"))


def default_variants(
    noise_rates: Sequence[tuple[float, float]] = ((0.01, 0.0), (0.05, 0.0), (0.0, 0.2), (0.02, 0.2)),
    top_ks: Sequence[int] = (1, 5, 10, 20),
) -> list[Variant]:
    full = _options()
    variants = [
        Variant("full (ensemble + depth filter)", full),
        Variant("w/o ensemble", _options(crop_ensemble=False)),
        Variant("w/o depth filter", _options(depth_filter=False)),
        Variant("w/o ensemble, w/o depth filter", _options(crop_ensemble=False, depth_filter=False)),
    ]
    for fp, fn in noise_rates:
        noise = {"labels_false_positive_rate": fp, "labels_false_negative_rate": fn}
        variants.append(Variant(f"noise fp={fp:g} fn={fn:g}", _options(**noise)))
        variants.append(Variant(f"noise fp={fp:g} fn={fn:g}, w/o ensemble", _options(crop_ensemble=False, **noise)))
    for k in top_ks:
        variants.append(Variant(f"top-{k} views", full, LocalizationOptions.preset("paper", top_k=k)))
    variants.append(Variant("top-all views", full, LocalizationOptions.preset("paper", top_k=None)))
    return variants


def run_ablations(
    scene_dirs: Sequence[str | Path],
    variants: Sequence[Variant] | None = None,
    out_dir: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate every variant on every scene; returns (and writes, with ``out_dir``) the results:
    ``ablations.json`` (per variant and kind: the report dict), ``ablations.md`` (the tables)."""
    from tagmap.evaluation.ground_truth import load_ground_truth

    variants = list(variants or default_variants())
    per_variant: dict[str, dict[str, list]] = {v.name: {"objects": [], "regions": []} for v in variants}
    for d in scene_dirs:
        frames = load_frames(d)
        gt = load_ground_truth(d)
        graph = grid_graph_for(gt)
        kinds = [k for k in ("objects", "regions") if gt.of_kind(k)]
        for v in variants:
            if progress:
                print(f"ablation {Path(d).name}: {v.name}", file=sys.stderr)
            _, proposals = build_evaluation_map(d, None, v.options, v.params, frames=frames)
            for kind in kinds:
                per_variant[v.name][kind].append(evaluate_scene(gt, proposals, kind, graph=graph).per_class)
    variants_out: dict[str, Any] = {}
    results = {"scenes": [str(d) for d in scene_dirs], "variants": variants_out, "real_tagger_notes": REAL_TAGGER_NOTES}
    for v in variants:
        entry = {"options": options_record(v.options, SceneInputs()), "top_k": v.params.top_k}
        for kind in ("objects", "regions"):
            if per_variant[v.name][kind]:
                entry[kind] = build_report(pool(per_variant[v.name][kind]), kind)
        variants_out[v.name] = entry
    if out_dir is not None:
        from tagmap.mapdir.atomic import write_text_atomic

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "ablations.json", json.dumps(results, indent=2) + "\n")
        write_text_atomic(out / "ablations.md", ablations_markdown(results))
    return results


def ablations_markdown(results: dict) -> str:
    text = [f"# Ablations on {len(results['scenes'])} procedural scene(s), labels tagger\n"]
    for kind in ("objects", "regions"):
        rows = [(name, v[kind]) for name, v in results["variants"].items() if kind in v]
        if not rows:
            continue
        paper = {m: {t: {"mean": val} for t, val in PAPER_TAG_MAP[kind][m].items()} for m in ("precision", "recall")}
        text.append(f"\n## {kind}\n\n")
        text.append(markdown_table(rows + [("paper: Tag Map, RAM (Matterport3D)", paper)], kind))
    text.append("\n## What a real tagger would add\n\n" + results["real_tagger_notes"] + "\n")
    return "".join(text)
