"""`tagmap export MAP_DIR --format ply|glb|rrd -o FILE`: a map's geometry for other tools.

Boxes of the proposals (every tag, or those named with --tag) as wireframes coloured by votes and
named by their ids, the frusta of the kept viewpoints that saw them, the pose graph, the path and
goal of `tagmap ask --json` (--path), and the mesh (--no-mesh leaves it out). World frame, metres.
  ply  binary PLY: vertex, edge (box_index, kind) and face elements; header comments map box index -> id
  glb  glTF binary: one node per box named by its id, plus frusta, pose_graph, path and mesh nodes
  rrd  a Rerun recording (mesh, boxes labelled by tag and id, cameras with thumbnails, pose graph);
       needs the optional extra tagmap[rerun] (rerun-sdk)

example:
  tagmap export demo_out/map --format glb -o map.glb
  tagmap export demo_out/map --format rrd -o map.rrd && rerun map.rrd
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_ask_path, add_command, add_flag, add_map_dir, add_output_file

    p = add_command(
        subparsers,
        "export",
        help="export boxes, frusta, pose graph and mesh as PLY, GLB or a Rerun recording",
        description=__doc__,
    )
    add_map_dir(p)
    p.add_argument("--format", required=True, choices=("ply", "glb", "rrd"), help="output format")
    add_output_file(p, "FILE", "file to write", required=True)
    p.add_argument(
        "--tag", action="append", default=[], metavar="TAG", help="only this tag's boxes and frusta (repeatable)"
    )
    add_ask_path(p, verb="add")
    p.add_argument("--no-mesh", action="store_true", help="leave the mesh out")
    p.add_argument(
        "--max-triangles", type=int, default=None, metavar="N", help="decimate the mesh to at most N triangles"
    )
    add_flag(
        p, "--frustum-depth-m", "--frustum-depth", type=float, default=0.3, metavar="M",
        help="frusta M metres deep (default 0.3)",
    )  # fmt: skip
    p.add_argument("--no-thumbnails", action="store_true", help="rrd: leave the cameras' image thumbnails out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.files import check_output_file
    from tagmap.viz.export import export
    from tagmap.viz.scene import MapScene, read_ask_json

    if not args.frustum_depth_m > 0:
        raise InputError(f"--frustum-depth-m must be > 0 (got {args.frustum_depth_m})")
    if args.max_triangles is not None and args.max_triangles < 1:
        raise InputError(
            f"--max-triangles must be >= 1 (got {args.max_triangles}); use --no-mesh to leave the mesh out"
        )
    suffix = "." + args.format
    if not str(args.output).lower().endswith(suffix):
        raise InputError(f"-o {args.output}: a {args.format} file should end in {suffix}")
    check_output_file(args.output, example=f"map{suffix}")
    ask = read_ask_json(args.path) if args.path else None
    scene = MapScene.open(args.map_dir)
    info = export(
        scene,
        args.format,
        args.output,
        tags=args.tag,
        ask=ask,
        with_mesh=not args.no_mesh,
        max_triangles=args.max_triangles,
        frustum_depth_m=args.frustum_depth_m,
        thumbnails=not args.no_thumbnails,
        progress=sys.stderr.isatty(),
    )
    for note in info["notes"]:
        print(f"tagmap export: {note}", file=sys.stderr)
    extra = ""
    if args.format == "rrd":
        extra = f", {info['cameras']} cameras ({info['thumbnails']} with thumbnails)"
    print(
        f"wrote {info['path']}: {info['boxes']} boxes, {info['frusta']} frusta, mesh {info['mesh_triangles']:,} "
        f"triangles{extra}",
        file=sys.stderr,
    )
    return 0
