"""The OpenAI Chat Completions ``tools`` entries of the tag map's tools (``tagmap.tools``)."""

from __future__ import annotations

MAX_SEARCH_K = 50  # the most tags search_tags returns


def tool_schemas(include_list_tags: bool = False, include_llm_tools: bool = False) -> list[dict]:
    """OpenAI Chat Completions ``tools`` entries for the paper's three tools, plus ``list_tags``
    and the two tools of the LLM loop (``search_tags``, ``set_navigation_goal``) when asked."""
    region = {
        "type": "string",
        "maxLength": 256,
        "description": "A region id returned by localize_tag, such as 'fridge#0'.",
    }
    point = {
        "type": "array",
        "items": {"type": "number", "minimum": -1.0e7, "maximum": 1.0e7},
        "minItems": 3,
        "maxItems": 3,
        "description": "A point [x, y, z] in metres, world frame.",
    }
    tools = [
        {
            "type": "function",
            "function": {
                "name": "localize_tag",
                "description": (
                    "Find where a tag (an object or place name from the map's vocabulary) is in the "
                    "scene. Returns region proposals with ids, votes (how many viewpoints agree; more "
                    "is more confident) and axis-aligned boxes in metres. A word that is not a tag is "
                    "matched to the tag nearest in meaning (the result then has 'requested' and "
                    "'used'), or returns found=false and the nearest tags of the map."
                ),
                "parameters": {
                    "type": "object",
                    "properties": {
                        "tag": {
                            "type": "string",
                            "maxLength": 256,
                            "description": "The tag to localize, such as 'fridge'.",
                        }
                    },
                    "required": ["tag"],
                    "additionalProperties": False,
                },
            },
        },
        {
            "type": "function",
            "function": {
                "name": "region_region_dist",
                "description": (
                    "Distance in metres between two regions: the walking path length over the "
                    "scene's pose graph when the map has one, else the straight-line distance between "
                    "their boxes (0 when they overlap). The result names the method used."
                ),
                "parameters": {
                    "type": "object",
                    "properties": {"r1": region, "r2": region},
                    "required": ["r1", "r2"],
                    "additionalProperties": False,
                },
            },
        },
        {
            "type": "function",
            "function": {
                "name": "point_region_dist",
                "description": (
                    "Distance in metres from a point to a region: the walking path length over the "
                    "pose graph when the map has one, else the straight-line distance to the box."
                ),
                "parameters": {
                    "type": "object",
                    "properties": {
                        "p": {**point, "description": "The point [x, y, z] in metres, world frame."},
                        "r": region,
                    },
                    "required": ["p", "r"],
                    "additionalProperties": False,
                },
            },
        },
    ]
    if include_list_tags:
        tools.append(
            {
                "type": "function",
                "function": {
                    "name": "list_tags",
                    "description": "List every tag of the map with the number of viewpoints that saw it.",
                    "parameters": {"type": "object", "properties": {}, "required": [], "additionalProperties": False},
                },
            }
        )
    if include_llm_tools:
        tools += [
            {
                "type": "function",
                "function": {
                    "name": "search_tags",
                    "description": (
                        "Find the map's tags nearest in meaning to a word or phrase (all tags, also those "
                        "not listed in the prompt), best first, with cosine similarity scores."
                    ),
                    "parameters": {
                        "type": "object",
                        "properties": {
                            "text": {
                                "type": "string",
                                "maxLength": 256,
                                "description": "What to look for, such as 'sofa'.",
                            },
                            "k": {
                                "type": "integer",
                                "minimum": 1,
                                "maximum": MAX_SEARCH_K,
                                "description": f"How many tags to return (default 10, at most {MAX_SEARCH_K}).",
                            },
                        },
                        "required": ["text"],
                        "additionalProperties": False,
                    },
                },
            },
            {
                "type": "function",
                "function": {
                    "name": "set_navigation_goal",
                    "description": (
                        "Set the robot's navigation goal to a region (a proposal id from localize_tag) or "
                        "to a point. Returns the goal (a free-space point from which the region is "
                        "reachable, the heading that faces it) and the path from the robot's start, "
                        "with its length in metres and its waypoints."
                    ),
                    "parameters": {
                        "type": "object",
                        "properties": {
                            "target": {
                                "anyOf": [region, point],
                                "description": "a proposal id such as 'fridge#0', or a point [x, y, z] in metres",
                            }
                        },
                        "required": ["target"],
                        "additionalProperties": False,
                    },
                },
            },
        ]
    return tools
