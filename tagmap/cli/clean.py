"""`tagmap clean OUT`: remove what a map directory's published map does not need.

Stage folders of other configurations (a successful build prunes them itself; this cleans OUT
folders of older builds or interrupted ones), `.partial` work of other configurations,
temporaries of dead processes and registrations of dead builds in build.lock. `--unlock` also
drops registrations of other hosts (a build that died there), `--caches` the embedding caches
tagmap wrote in `cache/`. Never the published map, `transcripts/` or files the pipeline did not
make (other files in `cache/` or `stages/` stay); refused while a build is running, and in a folder
that is not a map directory of the pipeline. `--dry-run` lists what would go.
"""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command

    p = add_command(
        subparsers,
        "clean",
        help="remove superseded stage folders, dead temporaries and stale locks from a map directory",
        description=__doc__,
        epilog="examples:\n  tagmap clean out --dry-run\n  tagmap clean out --unlock",
    )
    p.add_argument("out_dir", metavar="OUT", help="map directory of the pipeline (its --out-dir)")
    p.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    p.add_argument(
        "--unlock", action="store_true", help="also drop build.lock entries of other hosts (builds that died there)"
    )
    p.add_argument("--caches", action="store_true", help="also remove the embedding caches tagmap wrote in cache/")
    p.add_argument("--json", action="store_true", help="print what was removed as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.mapdir.cleanup import clean_out_dir

    result = clean_out_dir(args.out_dir, dry_run=args.dry_run, unlock=args.unlock, caches=args.caches)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    verb = "would remove" if args.dry_run else "removed"
    for name in result["removed"]:
        print(f"{verb} {name}")
    for entry in result["unlocked"]:
        print(f"unlocked {entry}")
    mib = result["bytes"] / 2**20
    print(f"{args.out_dir}: {verb} {len(result['removed'])} entries ({mib:.1f} MiB)", file=sys.stderr)
    if result["note"]:
        print(f"tagmap clean: {result['note']}", file=sys.stderr)
    return 0
