"""Tables and per-class plots from bench_fidelity.py results (issue 13, docs/evaluation.md).

    .venv/bin/python benchmarks/fidelity_report.py RESULTS_DIR [RESULTS_DIR ...] --out DIR

Reads every ``<variant>.json`` of the folders; writes ``DIR/fidelity_tables.md`` (per variant and
table, authors protocol: P@0.5 / P@1 / R@0.5 / R@1 for objects, P@1 / P@2 / R@1 / R@2 for
regions, plus box quality; the same under ``tagmap``), ``DIR/fidelity_per_class.md`` (per class
for the key variants, multi-instance classes marked ``*``) and ``DIR/fidelity_per_class_<table>.png``
(recall at 0.5 m / 1 m per class, key variants side by side).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

KEYS = ("paper", "default", "default_surface", "default_ratio")
TABLES = (
    "scannet/design/objects",
    "scannet/heldout/objects",
    "procedural/design/objects",
    "procedural/heldout/objects",
    "procedural/design/regions",
    "procedural/heldout/regions",
)


def f2(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def ths(table: str) -> tuple[str, str]:
    return ("0.5", "1.0") if table.endswith("objects") else ("1.0", "2.0")


def cells(entry: dict, proto: str, table: str, which: str = "mean") -> list[str]:
    a, (t1, t2) = entry[proto], ths(table)
    return [f2(a[m][t][which]) for m in ("precision", "recall") for t in (t1, t2)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fidelity_report", description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    res: dict[str, dict] = {}
    for folder in args.results:
        for p in sorted(Path(folder).glob("*.json")):
            r = json.loads(p.read_text())
            res.setdefault(r["variant"], {"variant": r["variant"], "tables": {}})["tables"].update(r["tables"])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = []
    for proto in ("authors", "tagmap"):
        lines.append(f"\n### Protocol `{proto}`\n")
        for table in TABLES:
            t1, t2 = ths(table)
            lines.append(f"\n{table}\n")
            lines.append(
                f"| variant | P@{t1} | P@{t2} | R@{t1} | R@{t2} | multi R@{t1} | IoU>=0.25 | centre m | proposals |"
            )
            lines.append("|---|---|---|---|---|---|---|---|---|")
            for name, r in res.items():
                e = r["tables"].get(table)
                if not e:
                    continue
                q = e["quality"]
                multi = f2(e[proto]["recall"][t1]["multi"])
                lines.append(
                    f"| {name} | " + " | ".join(cells(e, proto, table)) + f" | {multi} | "
                    f"{f2(q['instances_hit_iou25'])} | {f2(q['median_centre_error_m'])} | {q['proposals']} |"
                )
    (out / "fidelity_tables.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = [k for k in KEYS if k in res]
    per_class = []
    for table in ("scannet/heldout/objects", "procedural/heldout/objects", "procedural/heldout/regions"):
        entries = {k: res[k]["tables"].get(table) for k in keys}
        entries = {k: e for k, e in entries.items() if e}
        if not entries:
            continue
        t1, t2 = ths(table)
        multi = set(next(iter(entries.values()))["multi_classes"])
        classes = sorted(set().union(*(e["authors"]["recall"][t1]["per_class"] for e in entries.values())))
        per_class.append(f"\n{table}, protocol authors: P@{t1} / P@{t2} / R@{t1} / R@{t2} (* = multi-instance)\n")
        per_class.append("| class | " + " | ".join(entries) + " |")
        per_class.append("|---|" + "---|" * len(entries))
        for c in classes:
            row = []
            for e in entries.values():
                a = e["authors"]
                row.append(" ".join(f2(a[m][t]["per_class"].get(c)) for m in ("precision", "recall") for t in (t1, t2)))
            per_class.append(f"| {c}{'*' if c in multi else ''} | " + " | ".join(row) + " |")
        fig, axes = plt.subplots(1, 2, figsize=(max(8, 0.45 * len(classes) * 2), 4.5), sharey=True)
        x = np.arange(len(classes))
        w = 0.8 / len(entries)
        for ax, t in zip(axes, (t1, t2)):
            for i, (k, e) in enumerate(entries.items()):
                v = [e["authors"]["recall"][t]["per_class"].get(c) for c in classes]
                ax.bar(x + i * w, [np.nan if y is None else y for y in v], w, label=k)
            ax.set_xticks(x + 0.4 - w / 2)
            ax.set_xticklabels([c + ("*" if c in multi else "") for c in classes], rotation=60, ha="right", fontsize=7)
            ax.set_title(f"{table}: recall at {t} m (authors)", fontsize=9)
            ax.set_ylim(0, 1.05)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"fidelity_per_class_{table.split('/')[0]}_{table.split('/')[2]}.png", dpi=80)
        plt.close(fig)
    (out / "fidelity_per_class.md").write_text("\n".join(per_class) + "\n")
    print(f"wrote {out}/fidelity_tables.md, fidelity_per_class.md and plots", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
