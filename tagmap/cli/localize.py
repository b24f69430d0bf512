"""`tagmap localize MAP_DIR TAG [--json]` or `tagmap localize MAP_DIR --all`: 3D localization.

With TAG: prints that tag's region proposals, most votes first (`--json`: a JSON array of objects
with the columns of proposals.parquet). With `--all`: localizes every tag in one pass and writes
MAP_DIR/proposals.parquet atomically (and records the parameters under `parameters.proposals`
of manifest.json when the map has one). Localization is computed fresh with the parameters given here (defaults: the paper's).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time


def add_localization_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of every LocalizationParams field (shared by commands that localize)."""
    g = p.add_argument_group("localization parameters")
    g.add_argument("--voxel-size", type=float, default=0.2, metavar="M", help="voxel edge in metres (default 0.2)")
    g.add_argument(
        "--levels",
        default="0,0.25,0.5,0.75",
        metavar="L,L,...",
        help="normalized vote levels in [0, 1) (default 0,0.25,0.5,0.75)",
    )
    g.add_argument("--dbscan-eps", type=float, default=0.4, metavar="M", help="DBSCAN eps in metres (default 0.4)")
    g.add_argument("--dbscan-min-samples", type=int, default=5, metavar="N", help="DBSCAN min_samples (default 5)")
    g.add_argument(
        "--far-cap",
        type=float,
        default=10.0,
        metavar="M",
        help="frusta end at min(far plane, this) metres (default 10)",
    )
    g.add_argument(
        "--max-frustum-voxels",
        type=int,
        default=2_000_000,
        metavar="N",
        help="refuse a frustum that needs more voxels (default 2000000)",
    )
    g.add_argument("--weight-by-confidence", action="store_true", help="weight votes by tagger confidence")
    g.add_argument(
        "--top-k", type=int, default=None, metavar="K", help="use only the K most confident viewpoints of each tag"
    )


def params_from_args(args: argparse.Namespace):
    from tagmap.errors import InputError
    from tagmap.localize import LocalizationParams

    try:
        levels = tuple(float(x) for x in str(args.levels).split(",") if x.strip())
    except ValueError:
        raise InputError(f"--levels {args.levels!r}: give numbers in [0, 1) separated by commas, e.g. 0,0.5") from None
    return LocalizationParams(
        voxel_size_m=args.voxel_size,
        levels=levels,
        dbscan_eps_m=args.dbscan_eps,
        dbscan_min_samples=args.dbscan_min_samples,
        far_cap_m=args.far_cap,
        max_frustum_voxels=args.max_frustum_voxels,
        weight_by_confidence=args.weight_by_confidence,
        top_k=args.top_k,
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "localize", help="localize a tag (or --all tags) in 3D", description=__doc__.splitlines()[0]
    )
    p.add_argument("map_dir", metavar="MAP_DIR", help="map directory (viewpoints.parquet + tags.parquet)")
    p.add_argument("tag", metavar="TAG", nargs="?", help="the tag to localize")
    p.add_argument("--all", action="store_true", help="localize every tag and write MAP_DIR/proposals.parquet")
    p.add_argument("--json", action="store_true", help="print a JSON array of proposals (with TAG)")
    p.add_argument(
        "--progress", action="store_true", help="show progress bars on stderr (default with --all on a terminal)"
    )
    add_localization_arguments(p)
    p.set_defaults(func=run)


def _json_rows(table) -> list[dict]:
    rows = table.to_pylist()
    for r in rows:
        for k, v in r.items():
            if isinstance(v, float) and math.isnan(v):
                r[k] = None
    return rows


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tagmap import artifacts
    from tagmap.errors import InputError
    from tagmap.localize import localize_all

    if bool(args.tag) == bool(args.all):
        raise InputError("give either a TAG or --all (not both)")
    params = params_from_args(args)
    d = Path(args.map_dir)
    tm = artifacts.load_map(d)
    if args.all:
        t0 = time.perf_counter()
        progress = args.progress or sys.stderr.isatty()
        table = localize_all(tm, params, progress=progress)
        out = artifacts.write_proposals(d / artifacts.PROPOSALS_FILE, table)
        manifest = artifacts.read_manifest(d / artifacts.MANIFEST_FILE)
        if manifest is not None:
            # the pipeline's stage that writes proposals.parquet is "proposals"
            manifest.setdefault("parameters", {})["proposals"] = params.to_dict()
            artifacts.write_manifest(d / artifacts.MANIFEST_FILE, manifest)
        n_tags = len(set(table.column("tag").to_pylist()))
        print(
            f"wrote {out}: {table.num_rows} proposals of {n_tags}/{len(tm)} tags in {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
        )
        return 0
    if args.tag not in tm:
        from tagmap.tools import TagMapTools

        near = TagMapTools(tm, map_dir=d).resolver.nearest(args.tag, 5)  # by meaning (tagmap.llm.resolver)
        raise InputError(
            f"{args.tag!r} is not in the map ({d / artifacts.TAGS_FILE}); nearest tags by meaning: "
            + ", ".join(f"{t} ({s:.2f})" for t, s in near)
        )
    table = localize_all(tm, params, tags=[args.tag], progress=args.progress)
    if args.json:
        print(json.dumps(_json_rows(table), indent=2))
        return 0
    n_views = len(tm.observations(args.tag).rows)
    print(f"# {args.tag}: {n_views} viewpoints, {table.num_rows} proposals (box in metres)")
    print(f"{'proposal_id':<24} {'votes':>5} {'level':>5} {'n_vox':>6}  box [xmin ymin zmin] - [xmax ymax zmax]")
    for r in table.to_pylist():
        print(
            f"{r['proposal_id']:<24} {r['votes']:>5} {r['level']:>5.2f} {r['n_voxels']:>6}  "
            f"[{r['xmin']:.2f} {r['ymin']:.2f} {r['zmin']:.2f}] - [{r['xmax']:.2f} {r['ymax']:.2f} {r['zmax']:.2f}]"
        )
    return 0
