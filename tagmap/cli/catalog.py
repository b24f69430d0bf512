"""`tagmap catalog ROOT [-o catalog.parquet]`: one row per (scene, tag) over every map below ROOT.

Each row has the scene (the map directory's path below ROOT), the tag, its viewpoint counts, its
proposal count and best proposal (id, votes, box), the map's counts and its manifest fields
(tagmap version, creation time, run hash, tagger, input format, world up, scale source), so that
DuckDB, pandas or Polars answer questions across thousands of scenes. Columns:
schemas/catalog.schema.json; queries: docs/artifacts.md. Maps without proposals.parquet are
localized on the fly unless --no-localize.

example:
  tagmap catalog maps/ -o catalog.parquet
  duckdb -c "SELECT scene, best_votes FROM 'catalog.parquet' WHERE tag = 'fridge' ORDER BY best_votes DESC"
"""

from __future__ import annotations

import argparse
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_output_file

    p = add_command(
        subparsers, "catalog", help="write a Parquet catalog of every (scene, tag) below a folder", description=__doc__
    )
    p.add_argument("root", metavar="ROOT", help="folder holding map directories (at any depth)")
    add_output_file(p, "FILE", "Parquet file to write (default catalog.parquet)", default="catalog.parquet")
    p.add_argument(
        "--no-localize", action="store_true", help="leave the proposal columns null for maps without proposals.parquet"
    )
    p.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.collection import catalog, write_catalog
    from tagmap.errors import InputError
    from tagmap.files import check_output_file
    from tagmap.names import printable

    if not str(args.output).endswith(".parquet"):
        raise InputError(f"-o {args.output}: the catalog is a Parquet file; give a name ending in .parquet")
    check_output_file(args.output, example="catalog.parquet")
    t0 = time.perf_counter()
    table, info = catalog(args.root, localize=not args.no_localize, progress=args.progress)
    for scene, why in info["skipped"]:
        print(
            f"tagmap catalog: skipped {printable(scene, quote=False)}: {printable(why, quote=False)}", file=sys.stderr
        )
    write_catalog(args.output, table)
    print(
        f"wrote {args.output}: {info['n_rows']} rows (scene, tag) from {info['n_maps']} maps "
        f"({info['n_localized']} localized on the fly, {len(info['skipped'])} skipped) in "
        f"{time.perf_counter() - t0:.2f} s",
        file=sys.stderr,
    )
    return 0
