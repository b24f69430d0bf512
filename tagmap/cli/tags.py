"""`tagmap tags MAP_DIR`: the map's tags with the number of viewpoints that saw each."""

from __future__ import annotations

import argparse
import json
import os
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_map_dir

    p = add_command(
        subparsers,
        "tags",
        help="list the tags of a map with viewpoint counts",
        description=__doc__.splitlines()[0],
        epilog="examples:\n  tagmap tags demo_out/map\n  tagmap tags demo_out/map --json | head",
    )
    add_map_dir(p)
    p.add_argument("--json", action="store_true", help="print a JSON object {tag: count}")
    p.add_argument("--include-dropped", action="store_true", help="also count viewpoints that were filtered out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.mapdir import artifacts
    from tagmap.names import printable

    tm = artifacts.load_map(args.map_dir)
    counts = tm.tag_counts(kept_only=not args.include_dropped)
    if args.json:
        print(json.dumps(counts, indent=2))
        return 0
    try:
        for tag, n in counts.items():
            print(f"{n:>7}  {printable(tag, quote=False)}")  # a newline in a name cannot fake a row
        sys.stdout.flush()
    except BrokenPipeError:  # `tagmap tags MAP | head`: the reader left; not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
