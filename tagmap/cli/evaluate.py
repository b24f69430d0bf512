"""`tagmap evaluate MAP_DIR --gt GT [--kind objects|regions] [--out REPORT_DIR]`.

Precision / recall of a map's proposals against ground truth (paper section 4): writes
``report.json``, ``report.md`` (the paper's table layout, plus per class) and
``precision_recall.png``. GT is a scene folder with ``instances.json`` and ``mesh.ply``, an
mmdet3d instance-data prefix (ScanNet), or a box file (docs/evaluation.md). Proposals come from
the map's ``proposals.parquet``, or are localized now when it has none.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("evaluate", help="precision/recall of a map's proposals against ground truth (paper sec. 4)",
                              description=__doc__.splitlines()[0])
    p.add_argument("map_dir", metavar="MAP_DIR", help="map directory (viewpoints.parquet, tags.parquet, proposals.parquet)")
    p.add_argument("--gt", required=True, metavar="GT",
                   help="scene folder with instances.json + mesh.ply, mmdet3d prefix (.../instance_data/scene0000_00), or box file")
    p.add_argument("--kind", choices=("objects", "regions"), default="objects", help="label kind to evaluate (default objects)")
    p.add_argument("--out", metavar="REPORT_DIR", default=None, help="report folder (default MAP_DIR/evaluation-KIND)")
    p.add_argument("--spacing", type=float, default=0.5, help="grid graph spacing in metres (default 0.5, as the paper)")
    p.add_argument("--relocalize", action="store_true", help="localize the tags now even when proposals.parquet exists")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.report import report_markdown, write_report
    from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for, load_or_localize_proposals

    if not args.spacing > 0:
        raise InputError(f"--spacing {args.spacing}: give a positive grid spacing in metres")
    map_dir = Path(args.map_dir)
    gt = load_ground_truth(args.gt)
    if not gt.of_kind(args.kind):
        raise InputError(f"{args.gt}: has no {args.kind[:-1]} labels; use --kind "
                         f"{'regions' if args.kind == 'objects' else 'objects'} (ScanNet has objects only)")
    if args.relocalize:
        from tagmap.localize import LocalizationParams

        proposals = load_or_localize_proposals(map_dir, LocalizationParams())
    else:
        proposals = load_or_localize_proposals(map_dir)
    graph = grid_graph_for(gt, args.spacing)
    result = evaluate_scene(gt, proposals, args.kind, graph=graph)
    from tagmap.evaluation.report import build_report

    report = build_report(result.per_class, args.kind,
                          scenes=[{"name": gt.name, "gt": gt.source, "map_dir": str(map_dir),
                                   "grid_nodes": result.graph_nodes, "grid_edges": result.graph_edges,
                                   "grid_spacing_m": args.spacing}])
    out = Path(args.out) if args.out else map_dir / f"evaluation-{args.kind}"
    paths = write_report(out, report)
    print(report_markdown(report).split("\n## Per class")[0])
    print(f"wrote {paths['json']}, {paths['markdown']}, {paths['plot']}", file=sys.stderr)
    return 0
