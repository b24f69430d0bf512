"""`tagmap find ROOT TAG [--near TAG2 --within-m M] [--json]`: a tag's proposals in every map below ROOT.

A map directory is a folder with manifest.json, or viewpoints.parquet + tags.parquet at its top;
stages/ folders are never entered. The scene is the map directory's path below ROOT. Tags match by
normalised name (case, underscores and spaces do not matter; no model is loaded). Maps without
proposals.parquet are localized on the fly. With --near, each proposal gets its nearest proposal of
TAG2 in the same map, by the distance of the tool API's region_region_dist (over the pose graph
when the map has one, else Euclidean between boxes); --within-m M keeps those at most M metres away.
--json prints a list of {"scene", "map_dir", "tag", "proposal_id", "box": [xmin, ymin, zmin, xmax,
ymax, zmax], "votes", "near": {"proposal_id", "distance_m", "method"} | null}.

example:
  tagmap find maps/ fridge
  tagmap find maps/ "coffee table" --near couch --within-m 2 --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_flag

    p = add_command(
        subparsers, "find", help="find a tag's proposals across every map below a folder", description=__doc__
    )
    p.add_argument("root", metavar="ROOT", help="folder holding map directories (at any depth)")
    p.add_argument("tag", metavar="TAG", help="the tag to find, e.g. fridge")
    p.add_argument("--near", metavar="TAG2", help="pair each proposal with the nearest proposal of TAG2 in its map")
    add_flag(
        p, "--within-m", "--within", type=float, metavar="M",
        help="with --near: keep only proposals within M metres of TAG2",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the matches as a JSON list")
    p.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.collection import find
    from tagmap.names import printable

    def cell(text) -> str:  # a field of a tab-separated row: no tab or newline of a name splits it
        return printable(text, quote=False)

    t0 = time.perf_counter()
    res = find(args.root, args.tag, near=args.near, within_m=args.within_m, progress=args.progress)
    for scene, why in res.skipped:
        print(f"tagmap find: skipped {printable(scene, quote=False)}: {printable(why, quote=False)}", file=sys.stderr)
    if args.json:
        print(json.dumps(res.matches, indent=2))
    else:
        for m in res.matches:
            b = m["box"]
            line = (
                f"{cell(m['scene'])}\t{cell(m['proposal_id'])}\t{m['votes']} votes\t"
                f"[{b[0]:.2f} {b[1]:.2f} {b[2]:.2f}] - [{b[3]:.2f} {b[4]:.2f} {b[5]:.2f}]"
            )
            if m["near"]:
                n = m["near"]
                line += f"\t{n['distance_m']:.2f} m from {cell(n['proposal_id'])} ({n['method']})"
            print(line)
    within = f" within {args.within_m:g} m" if args.within_m is not None else ""
    near = f" near {printable(args.near)}{within}" if args.near else ""
    print(
        f"{len(res.matches)} proposals of {printable(args.tag)}{near} in {res.n_maps_with_tag} of {res.n_maps} maps "
        f"({res.n_localized} localized on the fly, {len(res.skipped)} skipped) in {time.perf_counter() - t0:.2f} s",
        file=sys.stderr,
    )
    return 0
