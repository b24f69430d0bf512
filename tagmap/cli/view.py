"""`tagmap view MAP_DIR [-o view.html] [--tag TAG] [--path ASK_JSON]`: one self-contained HTML file.

The page works offline from disk (plotly.js is embedded from the installed plotly package; no
CDN, no server): the mesh decimated to a budget (at most 200,000 triangles and 20 MB for the
whole file by default), a searchable tag list with viewpoint counts, the chosen tag's proposals as
boxes coloured by votes and labelled with their ids, the frusta of the viewpoints that saw it (at
most 200), the cameras, the pose graph, and with --path the goal and path of `tagmap ask --json`.
Open view.html#tag=NAME to start on another tag. Maps without proposals.parquet are localized
now, with the map's own parameters.

example:
  tagmap view demo_out/map -o view.html --tag fridge
  tagmap ask demo_out/map "heat up my lunch" --json > ask.json && tagmap view demo_out/map --path ask.json
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_ask_path, add_command, add_flag, add_map_dir, add_output_file

    p = add_command(subparsers, "view", help="write a self-contained 3D viewer (HTML) of a map", description=__doc__)
    add_map_dir(p)
    add_output_file(p, "FILE", "HTML file to write (default view.html)", default="view.html")
    p.add_argument(
        "--tag",
        metavar="TAG",
        help="tag shown first (default: the goal's tag of --path, else the most-seen tag with a region)",
    )
    add_ask_path(p)
    p.add_argument(
        "--max-triangles",
        type=int,
        default=200_000,
        metavar="N",
        help="decimate the mesh to at most N triangles (default 200000; 0 leaves the mesh out)",
    )
    p.add_argument(
        "--max-mb",
        type=float,
        default=20.0,
        metavar="MB",
        help="budget for the whole file in MB; the mesh is decimated further to fit (default 20)",
    )
    add_flag(
        p, "--frustum-depth-m", "--frustum-depth", type=float, default=0.3, metavar="M",
        help="draw frusta M metres deep (default 0.3)",
    )  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.cli.topdown import note_estimated_up
    from tagmap.errors import InputError
    from tagmap.files import check_output_file
    from tagmap.viz.scene import MapScene, read_ask_json
    from tagmap.viz.viewer import write_view

    if not args.frustum_depth_m > 0:
        raise InputError(f"--frustum-depth-m must be > 0 (got {args.frustum_depth_m})")
    if not args.max_mb > 0:
        raise InputError(f"--max-mb must be > 0 (got {args.max_mb})")
    check_output_file(args.output, example="view.html")
    ask = read_ask_json(args.path) if args.path else None
    scene = MapScene.open(args.map_dir)
    if args.tag:
        scene.require_tag(args.tag)
    note_estimated_up(scene, "view")
    info = write_view(
        scene,
        args.output,
        tag=args.tag,
        ask=ask,
        max_triangles=args.max_triangles,
        max_bytes=int(args.max_mb * 1e6),
        frustum_depth_m=args.frustum_depth_m,
        progress=sys.stderr.isatty(),
    )
    mesh = (
        "no mesh"
        if not info["n_triangles"]
        else f"mesh {info['n_triangles']:,} of {info['n_triangles_original']:,} triangles"
    )
    print(
        f"wrote {info['path']}: {info['bytes'] / 1e6:.1f} MB (budget {info['max_bytes'] / 1e6:.0f} MB), {mesh}, "
        f"{info['n_tags']} tags, showing {info['initial_tag']!r}",
        file=sys.stderr,
    )
    return 0
