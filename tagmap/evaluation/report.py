"""Evaluation reports: ``report.json``, a Markdown table laid out like the paper's tables, and a
precision / recall plot (PNG). Every file is written atomically.

``report.json``::

    {"kind": "objects", "thresholds_m": [0.1, 0.5, 1.0, 2.0],
     "precision": {"1.0": {"mean": 0.46, "per_class": {"bed": 0.65, ...}}, ...},
     "recall":    {"1.0": {"mean": 0.65, "per_class": {...}}, ...},
     "skipped_proposals": 0, "skipped_labels": 2,
     "counts": {"classes": .., "proposals": .., "instances": .., "per_class": {...}},
     "scenes": [{"name": .., "gt": .., "grid_nodes": .., "grid_edges": ..}],
     "protocol": {"name": "authors", "constants": {...}, "overrides": {...}}, ...}
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from tagmap.evaluation.metrics import ClassDistances, precision_recall, thresholds_for
from tagmap.mapdir.atomic import json_default, write_text_atomic
from tagmap.viz.plotting import plot_precision_recall  # noqa: F401  (the one plotting module; kept importable here)

# The paper's Tag Map rows (RAM, Matterport3D; tables 1 and 2): reference for comparisons.
PAPER_TAG_MAP = {
    "objects": {
        "precision": {"0.1": 0.28, "0.5": 0.39, "1.0": 0.46, "2.0": 0.53},
        "recall": {"0.1": 0.13, "0.5": 0.42, "1.0": 0.65, "2.0": 0.82},
    },
    "regions": {
        "precision": {"0.5": 0.46, "1.0": 0.50, "2.0": 0.54, "3.0": 0.56},
        "recall": {"0.5": 0.11, "1.0": 0.22, "2.0": 0.44, "3.0": 0.64},
    },
}
PAPER_ROW_NAME = "Tag Map, paper (RAM, Matterport3D)"


def build_report(
    per_class: Mapping[str, ClassDistances],
    kind: str,
    scenes: Sequence[Mapping] = (),
    extra: Mapping | None = None,
    protocol=None,
) -> dict:
    """``protocol`` (an ``EvalProtocol``): its threshold comparison is applied and it is recorded."""
    thresholds = thresholds_for(kind)
    pr = precision_recall(per_class, thresholds, protocol.threshold_comparison if protocol is not None else "<")
    report = {
        "kind": kind,
        "thresholds_m": list(thresholds),
        "precision": pr["precision"],
        "recall": pr["recall"],
        "skipped_proposals": pr["counts"]["skipped_proposals"],
        "skipped_labels": pr["counts"]["skipped_labels"],
        "counts": pr["counts"],
        "scenes": list(scenes),
        "paper_tag_map": PAPER_TAG_MAP[kind],
    }
    if protocol is not None:
        report["protocol"] = protocol.to_dict()
    if extra:
        report.update(extra)
    return report


def _fmt(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def markdown_table(rows: Sequence[tuple[str, Mapping]], kind: str) -> str:
    """Rows of (name, report-like {"precision": {t: {"mean"}}, "recall": ...}) as the paper lays
    out its tables: precision at the four thresholds, then recall at the same thresholds."""
    ts = [str(float(t)) for t in thresholds_for(kind)]
    title = "Object" if kind == "objects" else "Region"
    head = (
        f"| {title} Precision-Recall | "
        + " | ".join(f"P@{t} m" for t in ts)
        + " | "
        + " | ".join(f"R@{t} m" for t in ts)
        + " |"
    )
    sep = "|" + "---|" * (1 + 2 * len(ts))
    lines = [head, sep]
    for name, rep in rows:
        vals = []
        for metric in ("precision", "recall"):
            for t in ts:
                entry = rep.get(metric, {}).get(t)
                vals.append(_fmt(entry.get("mean") if isinstance(entry, Mapping) else entry))
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def per_class_table(report: Mapping) -> str:
    """The paper's class-wise table (appendix): one row per class."""
    kind = report["kind"]
    ts = [str(float(t)) for t in thresholds_for(kind)]
    classes = sorted(report["counts"]["per_class"])
    rows = []
    for c in classes:
        rows.append(
            (c, {m: {t: {"mean": report[m][t]["per_class"].get(c)} for t in ts} for m in ("precision", "recall")})
        )
    return markdown_table(rows, kind)


def report_markdown(report: Mapping, name: str = "Tag Map (this map)") -> str:
    kind = report["kind"]
    paper = {m: {t: {"mean": v} for t, v in PAPER_TAG_MAP[kind][m].items()} for m in ("precision", "recall")}
    c = report["counts"]
    proto = report.get("protocol")
    drop = bool(proto) and (proto or {})["constants"].get("class_without_proposals") == "drop"
    text = [
        f"# Evaluation: {kind}\n",
        (f"\nProtocol `{proto['name']}`: " + ", ".join(f"{k}={v}" for k, v in proto["constants"].items()) + "\n\n")
        if proto
        else "",
        markdown_table([(name, report), (PAPER_ROW_NAME, paper)], kind),
        f"\n{c['classes']} classes, {c['proposals']} proposals ({report['skipped_proposals']} skipped: no grid node), "
        f"{c['instances']} labelled instances ({report['skipped_labels']} skipped). Mean over classes; "
        "precision has no entry for a class without proposals, "
        + ("which has no recall entry either.\n" if drop else "whose instances count as recall 0.\n"),
        "\n## Per class\n\n",
        per_class_table(report),
    ]
    return "".join(text)


def write_report(out_dir: str | Path, report: Mapping, name: str = "Tag Map (this map)") -> dict[str, Path]:
    """``report.json``, ``report.md`` and ``precision_recall.png`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "report.json", json.dumps(report, indent=2, default=json_default) + "\n")
    write_text_atomic(out / "report.md", report_markdown(report, name))
    plot_precision_recall(report, out / "precision_recall.png")
    return {"json": out / "report.json", "markdown": out / "report.md", "plot": out / "precision_recall.png"}
