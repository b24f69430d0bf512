"""`tagmap simulate-views PREFIX --out-dir SCENE_DIR`: a scene folder of simulated views through a
scene given as labelled vertices (ScanNet, mmdet3d instance-data format).

A walk at head height looks around from standing points above visible floor; depth, instance
labels and colours come from z-buffering the vertices' splat surface; the dataset's real posed
images are added with rendered depth and labels. The folder (docs/scene-format.md) feeds the
pipeline (`--tagger labels`) and `tagmap evaluate --gt SCENE_DIR`.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_flag

    p = add_command(
        subparsers,
        "simulate-views",
        help="simulate a walk through an mmdet3d (ScanNet) scene into a scene folder",
        description=__doc__.splitlines()[0],
        epilog=(
            "example:\n  tagmap simulate-views ../shared/data/scannet_scene0000_00_mmdet3d/instance_data/scene0000_00 "
            "--out-dir scene0000_views"
        ),
    )
    p.add_argument("prefix", metavar="PREFIX", help="mmdet3d instance-data prefix, e.g. .../instance_data/scene0000_00")
    add_flag(
        p,
        "--out-dir",
        "--out",
        required=True,
        metavar="SCENE_DIR",
        help="scene folder to write (replaced if it is one)",
    )
    add_flag(
        p, "--spacing-m", "--spacing", type=float, default=1.0, metavar="M",
        help="grid step of the standing points in metres (default 1.0)",
    )  # fmt: skip
    p.add_argument("--yaws", type=int, default=8, help="headings per standing point (default 8)")
    add_flag(
        p, "--pitch-deg", "--pitch", type=float, default=-20.0, metavar="DEG",
        help="camera tilt in degrees, negative looks down (default -20)",
    )  # fmt: skip
    p.add_argument("--scale", type=float, default=0.25, help="image size relative to the dataset camera (default 0.25)")
    p.add_argument("--no-real-images", action="store_true", help="leave out the dataset's real posed images")
    p.add_argument("--no-mesh", action="store_true", help="do not write mesh.ply (the splat surface)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.evaluation.simulate import simulate_views

    out = simulate_views(
        args.prefix,
        args.out_dir,
        spacing_m=args.spacing_m,
        n_yaws=args.yaws,
        pitch_deg=args.pitch_deg,
        scale=args.scale,
        include_real_images=not args.no_real_images,
        write_mesh=not args.no_mesh,
    )
    print(f"wrote scene folder {out}", file=sys.stderr)
    return 0
