"""`tagmap localize MAP_DIR TAG [--json]` or `tagmap localize MAP_DIR --all`: 3D localization.

With TAG: prints that tag's region proposals, most votes first (`--json`: a JSON array of objects
with the columns of proposals.parquet). With `--all`: localizes every tag in one pass and writes
MAP_DIR/proposals.parquet atomically (and records the parameters under `parameters.proposals`
of manifest.json when the map has one). Localization is computed fresh with the parameters given
here (defaults: the measured recommendation of docs/localization.md; `--preset paper`: the paper's
algorithm as this project ran it before issue 13).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time


def add_localization_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of every LocalizationOptions field (shared by commands that localize)."""
    from tagmap.cli._options import add_options
    from tagmap.localization.options import LocalizationOptions

    add_options(p, LocalizationOptions, "localization parameters")


def params_from_args(args: argparse.Namespace):
    from tagmap.cli._options import options_from_args
    from tagmap.localization.options import LocalizationOptions

    return options_from_args(LocalizationOptions, args)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "localize",
        help="localize a tag (or --all tags) in 3D",
        description=__doc__.splitlines()[0],
        epilog=(
            "examples:\n  tagmap localize demo_out/map fridge --json\n"
            "  tagmap localize demo_out/map --all --voxel-size-m 0.1\n"
            "  tagmap localize demo_out/map chair --preset paper\n"
            "  tagmap localize demo_out/map chair --voting surface"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("map_dir", metavar="MAP_DIR", help="map directory (viewpoints.parquet + tags.parquet)")
    p.add_argument("tag", metavar="TAG", nargs="?", help="the tag to localize")
    p.add_argument("--all", action="store_true", help="localize every tag and write MAP_DIR/proposals.parquet")
    p.add_argument("--json", action="store_true", help="print a JSON array of proposals (with TAG)")
    p.add_argument(
        "--progress", action="store_true", help="show progress bars on stderr (default with --all on a terminal)"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="processes for --all (default: the cores this process may use, at most 4; results do not depend on it)",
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
    from tagmap.localization import localize_all

    if bool(args.tag) == bool(args.all):
        raise InputError("give either a TAG or --all (not both)")
    params = params_from_args(args)
    d = Path(args.map_dir)
    tm = artifacts.load_map(d)
    if args.all:
        t0 = time.perf_counter()
        progress = args.progress or sys.stderr.isatty()
        if args.workers is not None and args.workers < 1:
            raise InputError(f"--workers {args.workers}: must be at least 1; pass --workers 1 or more")
        table = localize_all(tm, params, progress=progress, workers=args.workers)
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
