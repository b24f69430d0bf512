"""An MCP stdio round trip with the SDK's own client: tools, a malformed call, resources."""

from __future__ import annotations

import json
import sys

import anyio
import pytest
from llm_helpers import no_network, offline_env, query_map  # noqa: F401

pytestmark = pytest.mark.usefixtures("no_network")


@pytest.fixture(scope="module")
def qmap(tmp_path_factory):
    return query_map(tmp_path_factory)


async def _round_trip(map_dir) -> dict:
    from mcp import ClientSession
    from mcp.client.stdio import StdioServerParameters, stdio_client

    params = StdioServerParameters(
        command=sys.executable,
        env=offline_env(),
        args=["-c", "import sys; from tagmap.cli import main; sys.exit(main())", "mcp", str(map_dir)],
    )
    out = {}
    async with stdio_client(params) as (read, write), ClientSession(read, write) as s:
        await s.initialize()
        out["tools"] = sorted(t.name for t in (await s.list_tools()).tools)
        out["localize"] = await s.call_tool("localize_tag", {"tag": "refrigerator"})
        pid = json.loads(out["localize"].content[0].text)["proposals"][0]["id"]
        out["goal"] = await s.call_tool("set_navigation_goal", {"target": pid})
        out["bad_type"] = await s.call_tool("localize_tag", {"tag": 12})
        out["bad_args"] = await s.call_tool("region_region_dist", {"r1": "fridge#0"})
        out["missing"] = await s.call_tool("localize_tag", {"tag": "spaceship"})
        out["resources"] = sorted(str(r.uri) for r in (await s.list_resources()).resources)
        out["prompt"] = (await s.read_resource("tagmap://prompt")).contents[0].text
        out["tags"] = json.loads((await s.read_resource("tagmap://tags")).contents[0].text)
        out["after"] = await s.call_tool("search_tags", {"text": "sofa", "k": 3})  # still serving
    return out


def test_mcp_stdio_round_trip(qmap):
    out = anyio.run(_round_trip, qmap)
    assert out["tools"] == [
        "list_tags",
        "localize_tag",
        "point_region_dist",
        "region_region_dist",
        "search_tags",
        "set_navigation_goal",
    ]
    loc = json.loads(out["localize"].content[0].text)
    assert not out["localize"].is_error and loc["tag"] == "fridge" and loc["requested"] == "refrigerator"
    goal = json.loads(out["goal"].content[0].text)
    assert goal["found"] and goal["goal"]["proposal_id"] == loc["proposals"][0]["id"]
    assert out["bad_type"].is_error and out["bad_args"].is_error
    missing = json.loads(out["missing"].content[0].text)
    assert not out["missing"].is_error and missing["found"] is False and len(missing["nearest_tags"]) == 5
    assert missing["reason"] and {"tag", "score"} == set(missing["candidates"][0])  # the ask answers' words
    assert out["resources"] == ["tagmap://prompt", "tagmap://tags"]
    assert out["prompt"].startswith("You are a helpful robot assistant.") and "- fridge\n" in out["prompt"]
    assert out["tags"]["n_tags"] == len(out["tags"]["tags"]) and out["tags"]["tags"][0]["tag"] == "wall"
    after = json.loads(out["after"].content[0].text)
    assert after["results"][0]["tag"] == "couch" and after["found"] is True and after["reason"] is None
