"""`tagmap evaluate MAP_DIR --gt GT [--kind objects|regions] [--protocol authors|tagmap] [--out-dir REPORT_DIR]`.

Precision / recall of a map's proposals against ground truth (paper section 4): writes
``report.json``, ``report.md`` (the paper's table layout, plus per class) and
``precision_recall.png``. GT is a scene folder with ``instances.json`` and ``mesh.ply``, an
mmdet3d instance-data prefix (ScanNet), or a box file (docs/evaluation.md). Proposals come from
the map's ``proposals.parquet`` (as ``tagmap localize`` shows them), or are localized with the
parameters the map records when it has none; ``--recompute`` localizes now (the map's parameters,
changed by any localization flag given).

``--protocol authors`` (default) scores as the authors' evaluation code did for the paper's
tables (6-neighbour lattice, hop counts, their inside test and proposal fallback; a class
without proposals drops out); ``--protocol tagmap`` is this project's earlier protocol.
``--protocol-option NAME=VALUE`` changes one constant (docs/evaluation.md lists them). The
report names the protocol and every constant.

Example:
  tagmap evaluate out/map --gt ../shared/data/scannet_scene0000_00_mmdet3d/instance_data/scene0000_00
  tagmap evaluate out/map --gt scene --kind regions --protocol tagmap --protocol-option connectivity=6
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

PROTOCOLS = ("authors", "tagmap")  # tagmap.evaluation.protocol.PROTOCOL_NAMES (not imported here: numpy-free)
DESCRIPTION = __doc__.split("\n\n", 1)[1].replace("``", "")


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_flag

    p = add_command(
        subparsers,
        "evaluate",
        help="precision/recall of a map's proposals against ground truth (paper sec. 4)",
        description=DESCRIPTION,
    )
    p.add_argument(
        "map_dir", metavar="MAP_DIR", help="map directory (viewpoints.parquet, tags.parquet, proposals.parquet)"
    )
    p.add_argument(
        "--gt",
        required=True,
        metavar="GT",
        help="scene folder with instances.json + mesh.ply, mmdet3d prefix (.../instance_data/scene0000_00), "
        "or box file",
    )
    p.add_argument(
        "--kind", choices=("objects", "regions"), default="objects", help="label kind to evaluate (default objects)"
    )
    p.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="authors",
        help="scoring rules: authors (default; the authors' evaluation code, as the paper's tables) or tagmap",
    )
    p.add_argument(
        "--protocol-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="change one protocol constant, e.g. connectivity=26 or threshold_comparison='<=' (repeatable; "
        "docs/evaluation.md lists them)",
    )
    add_flag(
        p, "--out-dir", "--out", metavar="REPORT_DIR", default=None,
        help="report folder (default MAP_DIR/evaluation-KIND-PROTOCOL)",
    )  # fmt: skip
    add_flag(
        p,
        "--spacing-m",
        "--spacing",
        type=float,
        metavar="M",
        default=None,
        help="grid graph spacing in metres (default: the protocol's, 0.5 as the paper)",
    )
    from tagmap.cli.localize import add_localization_arguments, add_recompute_argument

    add_recompute_argument(p)  # --recompute (--relocalize: the older spelling), as tagmap localize
    add_localization_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.protocol import get_protocol, parse_option
    from tagmap.evaluation.report import build_report, report_markdown, write_report
    from tagmap.evaluation.scene_eval import evaluate_scene, grid_graph_for, load_or_localize_proposals

    options = dict(parse_option(o) for o in args.protocol_option)
    if args.spacing_m is not None:
        if not args.spacing_m > 0:
            raise InputError(f"--spacing-m {args.spacing_m}: give a positive grid spacing in metres")
        options["spacing_m"] = float(args.spacing_m)
    protocol = get_protocol(args.protocol, options)
    map_dir = Path(args.map_dir)
    gt = load_ground_truth(args.gt)
    if not gt.of_kind(args.kind):
        raise InputError(
            f"{args.gt}: has no {args.kind[:-1]} labels; use --kind "
            f"{'regions' if args.kind == 'objects' else 'objects'} (ScanNet has objects only)"
        )
    from tagmap.cli.localize import recompute_params

    params = recompute_params(args, map_dir, allowed=args.recompute)  # the map's, changed by flags given
    proposals = load_or_localize_proposals(map_dir, params if args.recompute else None)
    graph = grid_graph_for(gt, protocol)
    result = evaluate_scene(gt, proposals, args.kind, graph=graph, protocol=protocol)
    report = build_report(
        result.per_class,
        args.kind,
        protocol=protocol,
        scenes=[
            {
                "name": gt.name,
                "gt": gt.source,
                "map_dir": str(map_dir),
                "grid_nodes": result.graph_nodes,
                "grid_edges": result.graph_edges,
                "grid_spacing_m": protocol.spacing_m,
            }
        ],
    )
    out = Path(args.out_dir) if args.out_dir else map_dir / f"evaluation-{args.kind}-{protocol.base}"
    paths = write_report(out, report)
    print(report_markdown(report).split("\n## Per class")[0])
    print(f"wrote {paths['json']}, {paths['markdown']}, {paths['plot']}", file=sys.stderr)
    return 0
