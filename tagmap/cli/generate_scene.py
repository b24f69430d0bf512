"""`tagmap generate-scene OUT_DIR` (or `--out-dir OUT_DIR`): a seeded procedural apartment rendered into a
scene folder."""

from __future__ import annotations

import argparse
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_flag, add_out_dir

    p = add_command(
        subparsers,
        "generate-scene",
        help="generate a seeded procedural apartment and render a walk-through into a scene folder",
        description=(
            "Lay out a procedural apartment (named rooms, doors, furniture with RAM tag names), render a "
            "walk-through with open3d raycasting into RGB, depth (uint16 mm) and instance-id images, and "
            "write the label-carrying scene folder of docs/scene-format.md. The same arguments give "
            "byte-identical output. An existing scene folder at OUT_DIR is replaced atomically."
        ),
        epilog="examples:\n  tagmap generate-scene flat --seed 3 --rooms 3 --frames 45\n"
        "  tagmap generate-scene flat --seed 3 --vary-heights",
    )
    add_out_dir(p, "scene folder to write (new, empty, or one generate-scene made earlier; other folders are refused)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the layout and furniture (default 0)")
    p.add_argument("--rooms", type=int, default=4, help="number of rooms, 1 to 10 (default 4)")
    p.add_argument(
        "--frames",
        type=int,
        default=60,
        help="frames along the walk-through (default 60; for SfM about 15 per room, 20 beyond 4 rooms)",
    )
    add_flag(
        p, "--width-px", "--width", type=int, default=320, metavar="PX", help="image width in pixels (default 320)"
    )
    add_flag(
        p, "--height-px", "--height", type=int, default=240, metavar="PX", help="image height in pixels (default 240)"
    )
    add_flag(
        p, "--hfov-deg", "--hfov", type=float, default=80.0, metavar="DEG",
        help="horizontal field of view in degrees (default 80)",
    )  # fmt: skip
    p.add_argument(
        "--supersample",
        type=int,
        default=1,
        help="colour rays per pixel along each axis (default 1; 2 looks smoother, 4x slower)",
    )
    p.add_argument(
        "--vary-heights",
        action="store_true",
        help="draw the camera height (1.1-1.8 m) and each door's height (1.95-2.2 m) from the seed "
        "(default: 1.5 m and 2.1 m; the layout is the same either way)",
    )
    # no progress bar: the global `tagmap -q`; --quiet here too, without overriding the global one
    p.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bar (as tagmap -q)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.cli._options import out_dir_of
    from tagmap.errors import InputError
    from tagmap.scenes.procedural import generate_apartment, render_walkthrough

    if not 1 <= args.supersample <= 4:
        raise InputError(f"--supersample {args.supersample}: use 1 to 4")
    out_dir = out_dir_of(args)
    if not 20.0 <= args.hfov_deg <= 150.0:
        raise InputError(f"--hfov-deg {args.hfov_deg}: use a field of view between 20 and 150 degrees")
    started = time.perf_counter()
    apartment = generate_apartment(seed=args.seed, n_rooms=args.rooms, vary_heights=args.vary_heights)
    out = render_walkthrough(
        apartment,
        out_dir,
        n_frames=args.frames,
        width=args.width_px,
        height=args.height_px,
        hfov_deg=args.hfov_deg,
        supersample=args.supersample,
        progress=not args.quiet,
    )
    rooms = ", ".join(r.name for r in apartment.rooms)
    print(
        f"wrote {out}: {args.frames} frames {args.width_px}x{args.height_px}, {len(apartment.rooms)} rooms ({rooms}), "
        f"{len(apartment.furniture)} objects, {len(apartment.triangles)} triangles "
        f"in {time.perf_counter() - started:.1f} s",
        file=sys.stderr,
    )
    return 0
