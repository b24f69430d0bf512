"""`tagmap verify MAP_DIR`: check that a map directory is one consistent, valid published map.

Prints one line per check: the manifest, every file it lists (size, sha256, the run hash each
Parquet file carries), then the loaders (the tag map, the proposals, the pose graph: values valid,
one build), then the map's metric scale and geometry report (warnings are printed as `warn` and
leave the exit code at 0). Exits 0 when every check passes, 1 when one fails (each failed line
says what and how to fix it), 2 when MAP_DIR cannot be read at all. docs/verify.md explains the checks.
"""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command

    p = add_command(
        subparsers,
        "verify",
        help="check a map directory's files against its manifest and its values",
        description=__doc__,
        epilog="examples:\n  tagmap verify demo_out/map\n  tagmap verify demo_out/map --json",
    )
    p.add_argument("map_dir", metavar="MAP_DIR", help="map directory (manifest.json, viewpoints.parquet, ...)")
    p.add_argument("--json", action="store_true", help="print the checks as a JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tagmap.errors import InputError
    from tagmap.mapdir.verify import verify_map
    from tagmap.names import printable

    d = Path(args.map_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder; pass a map directory (the --out-dir of a build)")
    checks = verify_map(d)
    ok = all(c["ok"] for c in checks)
    if args.json:
        print(json.dumps({"map_dir": str(d), "ok": ok, "checks": checks}, indent=2, allow_nan=False))
    else:
        for c in checks:
            mark = "FAIL" if not c["ok"] else "warn" if c.get("warning") else "ok  "
            print(f"{mark}  {c['check']:<26} {printable(c['message'], quote=False)}")
        n_bad = sum(not c["ok"] for c in checks)
        if ok:
            print(f"{d}: consistent")
        else:
            from tagmap.mapdir.integrity import rebuild_hint

            print(f"{d}: {n_bad} of {len(checks)} checks failed; {rebuild_hint(d)}")
    return 0 if ok else 1
