"""The map's tools over the Model Context Protocol (stdio), with the official ``mcp`` SDK 2.x
(``mcp.server.mcpserver.MCPServer``): ``tagmap mcp MAP``.

Tools: ``localize_tag``, ``region_region_dist``, ``point_region_dist``, ``search_tags``,
``set_navigation_goal``, ``list_tags`` (the same ``TagMapTools`` the LLM loop uses; the same
resolver and validation). Results are JSON text. A malformed call (wrong types, unknown
arguments, oversize strings) is answered as a tool error (``isError``), never a crash; a tag that
is not in the map is a normal result with ``found: false`` and ``nearest_tags``.

Resources: ``tagmap://prompt`` (the system prompt of this map, as ``tagmap ask`` sends it) and
``tagmap://tags`` (the tags with viewpoint counts, JSON).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

from pydantic import Field

Tag = Annotated[str, Field(max_length=256, description="A tag of the map, such as 'fridge'.")]
Region = Annotated[str, Field(max_length=256, description="A region id from localize_tag, such as 'fridge#0'.")]
Point = Annotated[list[float], Field(min_length=3, max_length=3, description="[x, y, z] in metres, world frame.")]
Text = Annotated[str, Field(max_length=256, description="What to look for.")]
K = Annotated[int, Field(ge=1, le=50, description="How many tags (default 10).")]
Target = Annotated[
    Region | Point, Field(description="a proposal id such as 'fridge#0', or a point [x, y, z] in metres")
]

PROMPT_URI = "tagmap://prompt"
TAGS_URI = "tagmap://tags"


def build_server(map_dir: str | os.PathLike, tools=None):
    """An ``MCPServer`` for one map (``run()`` serves it on stdio)."""
    from mcp.server.mcpserver import MCPServer
    from mcp.server.mcpserver.exceptions import ToolError

    from tagmap.llm.prompt import system_prompt
    from tagmap.tools import TagMapTools, tool_schemas

    d = Path(map_dir)
    tools = tools or TagMapTools.open(d)
    descriptions = {s["function"]["name"]: s["function"]["description"] for s in tool_schemas(True, True)}
    app = MCPServer(
        name="tagmap",
        instructions=(
            f"Tools over the tag map {d.resolve()}: localize tags, measure distances, set navigation goals. "
            f"Read {PROMPT_URI} for the system prompt with the map's tags, {TAGS_URI} for the tag list."
        ),
    )

    def run(name: str, args: dict) -> str:
        out = tools.call(name, args)
        if "error" in out:
            raise ToolError(out["error"])
        return tools.result_json(out)

    @app.tool(description=descriptions["localize_tag"], structured_output=False)
    def localize_tag(tag: Tag) -> str:
        return run("localize_tag", {"tag": tag})

    @app.tool(description=descriptions["region_region_dist"], structured_output=False)
    def region_region_dist(r1: Region, r2: Region) -> str:
        return run("region_region_dist", {"r1": r1, "r2": r2})

    @app.tool(description=descriptions["point_region_dist"], structured_output=False)
    def point_region_dist(p: Point, r: Region) -> str:
        return run("point_region_dist", {"p": p, "r": r})

    @app.tool(description=descriptions["search_tags"], structured_output=False)
    def search_tags(text: Text, k: K = 10) -> str:
        return run("search_tags", {"text": text, "k": k})

    @app.tool(description=descriptions["set_navigation_goal"], structured_output=False)
    def set_navigation_goal(target: Target) -> str:
        return run("set_navigation_goal", {"target": target})

    @app.tool(description=descriptions["list_tags"], structured_output=False)
    def list_tags() -> str:
        return run("list_tags", {})

    @app.resource(
        PROMPT_URI,
        name="system_prompt",
        mime_type="text/plain",
        description="The system prompt tagmap sends to an LLM for this map (the paper's, with the tags).",
    )
    def prompt_resource() -> str:
        return system_prompt(tools.resolver.tags)

    @app.resource(
        TAGS_URI,
        name="tags",
        mime_type="application/json",
        description="The map's tags, most-seen first, with the number of viewpoints that saw each.",
    )
    def tags_resource() -> str:
        counts = tools.tag_map.tag_counts()
        return json.dumps({"n_tags": len(counts), "tags": [{"tag": t, "n_viewpoints": n} for t, n in counts.items()]})

    return app


def serve(map_dir: str | os.PathLike) -> None:
    """Serve one map on stdio until the client closes the connection."""
    build_server(map_dir).run()
