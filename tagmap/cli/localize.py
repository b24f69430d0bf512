"""`tagmap localize MAP_DIR TAG [--json]` or `tagmap localize MAP_DIR --all`: 3D localization.

With TAG: that tag's region proposals, most votes first, as the map publishes them: the rows of
MAP_DIR/proposals.parquet (a map without one is localized with the parameters its manifest
records), so `table#0` names the same box here, in `TagMapTools` and in proposals.parquet. TAG
is looked up like the tools do (case and spaces ignored, else the tag nearest by meaning above
the resolver's threshold; otherwise the nearest tags are listed). `--recompute` localizes now,
with the map's parameters changed by any localization flag given (`--relocalize` is the older
spelling). `--preset paper` (with `--recompute` or `--all`) starts from the paper's algorithm as
this project ran it before issue 13. The flags come in four groups (voxel voting, clustering,
peaks, regions); modes that were measured and lost are accepted but not listed (docs/localization.md,
"Experimental modes"). `--json`: a JSON array of objects with the columns of proposals.parquet.

With `--all`: localizes every tag now (the map's parameters, changed by the flags given) and
republishes MAP_DIR/proposals.parquet as part of the map: the manifest records the parameters
under `parameters.proposals`, the new file's hash and a new run hash, so the map stays one
consistent unit (a later pipeline build with its own parameters publishes its proposals again).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time


def add_localization_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of every LocalizationOptions field; only the flags given enter the namespace
    (the others come from the map's manifest)."""
    from tagmap.cli._options import add_options
    from tagmap.localization.options import LocalizationOptions

    add_options(p, LocalizationOptions, "localization parameters (default: the map's, from its manifest)")


def add_recompute_argument(p: argparse.ArgumentParser) -> None:
    """``--recompute`` (alias ``--relocalize``): localize now instead of reading proposals.parquet."""
    p.add_argument(
        "--recompute",
        "--relocalize",
        dest="recompute",
        action="store_true",
        help="localize now (the map's parameters, changed by the localization flags given) instead of reading "
        "proposals.parquet",
    )


def recompute_params(args: argparse.Namespace, map_dir, allowed: bool):
    """The localization options to compute with: the map's (manifest), changed by the flags given.
    Flags given without ``allowed`` (``--recompute`` / ``--all``) are refused: they would not be used."""
    from tagmap.cli._options import experimental_note, given_options
    from tagmap.errors import InputError
    from tagmap.localization.options import LocalizationOptions
    from tagmap.tools import map_localization_options

    given = given_options(LocalizationOptions, args)
    preset = getattr(args, "preset", None)
    if (given or preset) and not allowed:
        flag = LocalizationOptions.option_field(next(iter(given))).flag if given else "--preset"
        raise InputError(
            f"{flag} changes how tags are localized, but the map's proposals.parquet is read as published; "
            "add --recompute to localize now with it"
        )
    base = map_localization_options(map_dir)
    from_preset = dict(LocalizationOptions.PRESETS[preset]) if preset else {}
    options = LocalizationOptions.from_dict({**base.to_dict(), **from_preset, **given})
    note = experimental_note(LocalizationOptions.from_dict(given), preset)
    if note:
        print(note, file=sys.stderr)
    return options


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_map_dir

    p = add_command(
        subparsers,
        "localize",
        help="a tag's region proposals in 3D (as published), or localize --all tags anew",
        description=__doc__,
        epilog=(
            "examples:\n  tagmap localize demo_out/map fridge --json\n"
            "  tagmap localize demo_out/map fridge --recompute --voxel-size-m 0.1\n"
            "  tagmap localize demo_out/map chair --recompute --preset paper\n"
            "  tagmap localize demo_out/map chair --recompute --voting surface\n"
            "  tagmap localize demo_out/map --all --voxel-size-m 0.1"
        ),
    )
    add_map_dir(p)
    p.add_argument("tag", metavar="TAG", nargs="?", help="the tag to localize")
    p.add_argument("--all", action="store_true", help="localize every tag now and republish MAP_DIR/proposals.parquet")
    p.add_argument("--json", action="store_true", help="print a JSON array of proposals (with TAG)")
    add_recompute_argument(p)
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


def _json_rows(rows: list[dict]) -> list[dict]:
    for r in rows:
        for k, v in r.items():
            if isinstance(v, float) and not math.isfinite(v):
                r[k] = None
    return rows


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tagmap.errors import InputError

    if bool(args.tag) == bool(args.all):
        raise InputError("give either a TAG or --all (not both)")
    d = Path(args.map_dir)
    if args.all:
        return _localize_all(args, d)
    return _localize_one(args, d)


def _localize_all(args: argparse.Namespace, d) -> int:
    from tagmap.errors import InputError
    from tagmap.localization import localize_all
    from tagmap.mapdir import artifacts
    from tagmap.mapdir.publish import republish_proposals

    params = recompute_params(args, d, allowed=True)
    tm = artifacts.load_map(d)
    t0 = time.perf_counter()
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: must be at least 1; pass --workers 1 or more")
    table = localize_all(tm, params, progress=args.progress or sys.stderr.isatty(), workers=args.workers)
    out = republish_proposals(d, table, params)
    n_tags = len(set(table.column("tag").to_pylist()))
    print(
        f"wrote {out}: {table.num_rows} proposals of {n_tags}/{len(tm)} tags in {time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
    )
    return 0


def _localize_one(args: argparse.Namespace, d) -> int:
    from tagmap.errors import InputError
    from tagmap.names import printable
    from tagmap.tools import TagMapTools

    tools = TagMapTools.open(d)
    source = "proposals.parquet" if tools.has_published_proposals else "computed with the map's parameters"
    if args.recompute:
        params = recompute_params(args, d, allowed=True)
        tools = TagMapTools(tools.tag_map, None, tools.pose_graph, params, map_dir=d)
        source = "computed now (--recompute)"
    else:
        recompute_params(args, d, allowed=False)  # refuses localization flags without --recompute
    res = tools.resolve(str(args.tag))
    if not res.found:
        near = res.nearest or [(t, None) for t in tools.tag_map.unique_tags()[:5]]
        if not near:
            raise InputError(f"{args.tag!r}: the map ({d}) has no tags")
        shown = ", ".join(printable(t) if s is None else f"{printable(t)} ({s:.2f})" for t, s in near)
        raise InputError(f"{args.tag!r} is not in the map ({d}); nearest tags by meaning: {shown}")
    tag = res.used
    if res.snapped:
        print(f"tagmap: {args.tag!r} is not a tag of the map; used the nearest by meaning, {tag!r} "
              f"(cosine {res.score:.2f})", file=sys.stderr)  # fmt: skip
    elif res.method == "synonym":
        print(f"tagmap: {args.tag!r} is not a tag of the map; used {tag!r}, which it names", file=sys.stderr)
    rows = [dict(r) for r in tools.proposals_of(tag)]
    if args.json:
        print(json.dumps(_json_rows(rows), indent=2, allow_nan=False))
        return 0
    n_views = len(tools.tag_map.observations(tag).rows)
    print(f"# {printable(tag, quote=False)}: {n_views} viewpoints, {len(rows)} proposals, {source} (box in metres)")
    print(f"{'proposal_id':<24} {'votes':>5} {'level':>5} {'n_vox':>6}  box [xmin ymin zmin] - [xmax ymax zmax]")
    for r in rows:
        print(
            f"{printable(r['proposal_id'], quote=False):<24} {r['votes']:>5} {r['level']:>5.2f} {r['n_voxels']:>6}  "
            f"[{r['xmin']:.2f} {r['ymin']:.2f} {r['zmin']:.2f}] - [{r['xmax']:.2f} {r['ymax']:.2f} {r['zmax']:.2f}]"
        )
    return 0
