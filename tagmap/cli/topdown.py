"""`tagmap topdown MAP_DIR [--tag TAG ...] [--path ASK_JSON] -o map.png`: a top-down picture of a map.

An orthographic view along the world's up vector with a floor-plan look: mesh surface samples
sliced by height above the floor (floor light grey; 0.25 m to 1.9 m above it, walls and
furniture, dark grey; a mesh with the scene's colours is drawn in them, seen from above), the
proposals of the given tags (outlines seen from above, labelled with id and votes), the cameras
with their viewing directions, the pose graph, the path and goal of `tagmap ask --json`, and a
scale bar. Without --tag (or an ask goal) the best box of each of the five most-seen tags that
have proposals is drawn, and the command says which. Up comes from the manifest's
conventions.world_up; when it is unknown it is estimated (the cameras' mean up, refined by the
mesh's floor) and said in one line.

example:
  tagmap topdown demo_out/map --tag fridge --tag bed -o map.png
"""

from __future__ import annotations

import argparse
import sys

MOST_SEEN_TAGS = 5  # drawn when no --tag is given


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_ask_path, add_command, add_map_dir, add_output_file

    p = add_command(
        subparsers, "topdown", help="write a top-down floor-plan picture (PNG) of a map", description=__doc__
    )
    add_map_dir(p)
    add_output_file(p, "PNG", "PNG file to write (default topdown.png)", default="topdown.png")
    p.add_argument("--tag", action="append", default=[], metavar="TAG", help="draw this tag's proposals (repeatable)")
    add_ask_path(p)
    p.add_argument("--best-only", action="store_true", help="draw only each tag's best proposal")
    p.add_argument("--no-graph", action="store_true", help="leave the pose graph out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.files import check_output_file
    from tagmap.viz.plotting import TopdownOptions, write_topdown
    from tagmap.viz.scene import MapScene, read_ask_json

    if not str(args.output).lower().endswith(".png"):
        raise InputError(f"-o {args.output}: the picture is a PNG; give a file name ending in .png")
    check_output_file(args.output, example="topdown.png")
    ask = read_ask_json(args.path) if args.path else None
    scene = MapScene.open(args.map_dir)
    tags = [scene.require_tag(t) for t in args.tag]
    if ask is not None and ask.goal and ask.goal.get("tag"):
        goal_tag = scene.resolve_tag(str(ask.goal["tag"]))
        if goal_tag and goal_tag not in tags:
            tags.append(goal_tag)
    best_only = args.best_only
    if not tags:
        tags = most_seen_tags(scene)
        best_only = True
        if tags:
            from tagmap.names import printable

            shown = ", ".join(printable(t, quote=False) for t in tags)
            print(
                f"tagmap topdown: no --tag: drawing the best box of the {len(tags)} most-seen tags ({shown})",
                file=sys.stderr,
            )
    note_estimated_up(scene, "topdown")
    info = write_topdown(
        scene,
        args.output,
        TopdownOptions(tags=tags, ask=ask, max_proposals=1 if best_only else None, show_graph=not args.no_graph),
    )
    print(
        f"wrote {info['path']}: {info.get('n_boxes', 0)} boxes of {len(tags)} tags, "
        f"{info.get('n_viewpoints', 0)} cameras, scale bar {info['scale_bar_m']:g} m",
        file=sys.stderr,
    )
    return 0


def note_estimated_up(scene, command: str) -> None:
    """Say in one line on stderr how the world's up was estimated when the manifest does not know it."""
    up = scene.world_up()
    if not up.known:
        print(f"tagmap {command}: {up.note()}", file=sys.stderr)


def most_seen_tags(scene, n: int = MOST_SEEN_TAGS) -> list[str]:
    """The ``n`` tags seen by the most kept viewpoints that have at least one proposal."""
    counts = scene.tag_counts()
    props = scene.all_proposals(list(counts))
    return [t for t in counts if props.get(t)][:n]
