"""`tagmap mcp MAP`: serve a map's tools over the Model Context Protocol on stdio (official `mcp`
SDK), so MCP clients and agent frameworks can localize tags, measure distances and set goals.
Tools: localize_tag, region_region_dist, point_region_dist, search_tags, set_navigation_goal,
list_tags; resources: tagmap://prompt (the system prompt with the map's tags) and tagmap://tags.
Malformed calls are answered as tool errors. stdout carries the protocol; notes go to stderr.

examples:
  tagmap mcp demo_out/map
  # an MCP client configuration: {"command": "tagmap", "args": ["mcp", "/path/to/map"]}
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_map_dir

    p = add_command(
        subparsers,
        "mcp",
        help="serve a map's tools over MCP (stdio)",
        description=__doc__.split("\n\nexamples:")[0],
        epilog="examples:" + __doc__.split("examples:")[1],
    )
    add_map_dir(p, metavar="MAP")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.cli.ask import one_blas_thread

    one_blas_thread()
    from tagmap.llm.mcp_server import serve
    from tagmap.mapdir import artifacts

    artifacts.load_map(args.map_dir)  # a bad MAP fails here, with one line, before serving
    serve(args.map_dir)
    return 0
