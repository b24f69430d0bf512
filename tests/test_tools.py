"""The paper's tool API: JSON results, unknown tags, Euclidean and pose-graph distances, dispatch."""

from __future__ import annotations

import json
import math

import pyarrow as pa
import pytest
from viewpoint_helpers import viewpoint_table

from tagmap.localization import localize_all
from tagmap.mapdir import artifacts
from tagmap.posegraph import PoseGraph
from tagmap.tag_map import TagMap
from tagmap.tools import TagMapTools, tool_schemas
from tagmap.viewpoints import ViewpointTable, look_at


def viewpoints(poses) -> ViewpointTable:
    return viewpoint_table(poses, image_path="{i}.png", depth_p80=1.0)


@pytest.fixture
def crossing_map() -> TagMap:
    vt = viewpoints([look_at([0, 0, 0], [1, 0, 0]), look_at([2, -2, 0], [0, 1, 0]), look_at([50, 50, 0], [1, 0, 0])])
    return TagMap.from_dict(vt, {"mug": ["v0", "v1"], "sofa": ["v2"], "coffee table": ["v0", "v2"]})


def boxes_table(boxes: dict[str, list[float]]) -> pa.Table:
    rows = {
        "tag": [],
        "proposal_id": [],
        "votes": [],
        "level": [],
        "n_voxels": [],
        **{c: [] for c in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")},
    }
    for pid, b in boxes.items():
        rows["tag"].append(pid.rsplit("#", 1)[0])
        rows["proposal_id"].append(pid)
        rows["votes"].append(3)
        rows["level"].append(0.75)
        rows["n_voxels"].append(10)
        for c, v in zip(("xmin", "ymin", "zmin", "xmax", "ymax", "zmax"), b):
            rows[c].append(float(v))
    return pa.table(rows)


@pytest.fixture
def box_map(crossing_map) -> TagMapTools:
    proposals = boxes_table(
        {"mug#0": [0, 0, 0, 1, 1, 1], "sofa#0": [3, 0, 0, 4, 1, 1], "coffee table#0": [0.5, 0.5, 0.5, 2, 2, 2]}
    )
    return TagMapTools(crossing_map, proposals)


def test_localize_tag_matches_localization_and_is_json(crossing_map):
    tools = TagMapTools(crossing_map)  # proposals computed lazily
    out = tools.localize_tag("mug")
    json.dumps(out)
    ref = localize_all(crossing_map, tags=["mug"]).to_pylist()
    assert out["found"] and out["tag"] == "mug" and out["n_viewpoints"] == 2
    assert [p["id"] for p in out["proposals"]] == [r["proposal_id"] for r in ref] == ["mug#0"]
    p = out["proposals"][0]
    assert p["votes"] == 2
    assert p["box"]["min"] == pytest.approx([ref[0]["xmin"], ref[0]["ymin"], ref[0]["zmin"]])
    assert p["center"] == pytest.approx([(ref[0][a + "min"] + ref[0][a + "max"]) / 2 for a in "xyz"])
    assert tools.localize_tag("  MUG ")["tag"] == "mug"
    assert tools.localize_tag("coffee_table")["found"]


def test_unknown_tags_snap_by_meaning_or_list_the_nearest_by_meaning(crossing_map):
    """Meaning, not spelling (this test replaced a difflib one on purpose): 'couch' is the map's
    'sofa' (cosine 0.86, above the resolver's threshold), and the result says so; 'fridge' is like
    nothing in the map, so it is not found and the nearest tags are ranked by meaning."""
    tools = TagMapTools(crossing_map)
    out = tools.localize_tag("couch")
    assert out["found"] and out["tag"] == "sofa" and out["requested"] == "couch" and out["used"] == "sofa"
    assert out["similarity"] >= 0.8 and [p["id"] for p in out["proposals"]] == ["sofa#0"]
    miss = tools.localize_tag("fridge")
    assert miss == {
        "found": False,
        "tag": "fridge",
        "message": "'fridge' is not in the map",
        "reason": "'fridge' is not in the map",
        "candidates": miss["candidates"],
        "nearest_tags": miss["nearest_tags"],
    }
    assert {c["tag"] for c in miss["candidates"]} <= set(crossing_map.unique_tags())
    assert sorted(miss["nearest_tags"]) == ["coffee table", "mug", "sofa"]
    scores = dict(tools.resolver.nearest("fridge", 3))
    assert miss["nearest_tags"] == sorted(scores, key=lambda t: -scores[t])
    assert "requested" not in tools.localize_tag("mug") and tools.localize_tag("mug")["tag"] == "mug"


def test_euclidean_distances_between_boxes(box_map):
    d = box_map.region_region_dist("mug#0", "sofa#0")
    assert d["method"] == "euclidean" and d["distance_m"] == pytest.approx(2.0) and d["found"]
    assert box_map.region_region_dist("mug#0", "coffee table#0")["distance_m"] == 0.0  # overlap
    # corner to corner: gap (2, 0, 0) and (0, 0, 1)... sofa to table: x gap 1, y 0, z 0
    assert box_map.region_region_dist("sofa#0", "coffee table#0")["distance_m"] == pytest.approx(1.0)
    p = box_map.point_region_dist([0.5, 0.5, 3.0], "mug#0")
    assert p["method"] == "euclidean" and p["distance_m"] == pytest.approx(2.0)
    assert box_map.point_region_dist([4.0, 4.0, 1.0], "sofa#0")["distance_m"] == pytest.approx(3.0)
    assert box_map.point_region_dist([0.5, 0.5, 0.5], "mug#0")["distance_m"] == 0.0
    json.dumps(p)


def test_bad_regions_and_points_are_results(box_map):
    r = box_map.region_region_dist("mug#7", "sofa#0")
    assert not r["found"] and "mug#0" in r["message"]
    r = box_map.region_region_dist("fridge", "sofa#0")
    assert not r["found"] and "proposal ids" in r["message"]
    r = box_map.region_region_dist("printer#0", "sofa#0")
    assert not r["found"] and "nearest_tags" in r
    assert box_map.region_region_dist("couch#0", "mug#0")["distance_m"] == pytest.approx(2.0)  # snapped
    assert not box_map.point_region_dist([1, 2], "mug#0")["found"]
    assert not box_map.point_region_dist(["a", 1, 2], "mug#0")["found"]
    assert box_map.point_region_dist({"x": 0.5, "y": 0.5, "z": 3}, "mug#0")["distance_m"] == pytest.approx(2.0)


def corridor_graph() -> PoseGraph:
    xs = [0.5, 1.5, 2.5, 3.5]
    nodes = pa.table(
        {
            "node_id": pa.array(range(4), pa.int32()),
            "viewpoint_id": [f"v{i}" for i in range(4)],
            "x": xs,
            "y": [2.0] * 4,
            "z": [0.5] * 4,
        }
    )
    edges = pa.table(
        {"src": pa.array([0, 1, 2], pa.int32()), "dst": pa.array([1, 2, 3], pa.int32()), "length_m": [1.0, 1.0, 1.0]}
    )
    return PoseGraph.from_tables(nodes, edges)


def test_pose_graph_distances(crossing_map, box_map):
    tools = TagMapTools(
        crossing_map, boxes_table({"mug#0": [0, 0, 0, 1, 1, 1], "sofa#0": [3, 0, 0, 4, 1, 1]}), corridor_graph()
    )
    d = tools.region_region_dist("mug#0", "sofa#0")
    # legs of 1 m from each box's face to the corridor (y = 2), 3 m along it
    assert d["method"] == "pose_graph" and d["distance_m"] == pytest.approx(5.0)
    assert d["euclidean_m"] == pytest.approx(2.0)
    assert d["path"]["entry_node"] == 0 and d["path"]["exit_node"] == 3
    p = tools.point_region_dist([0.5, 2.5, 0.5], "sofa#0")
    assert p["method"] == "pose_graph" and p["distance_m"] == pytest.approx(0.5 + 3.0 + 1.0)
    json.dumps(d)
    # a graph that falls apart: unreachable, still a result
    g = corridor_graph()
    broken = PoseGraph(g.positions, [0, 2], [1, 3], [1.0, 1.0])
    u = TagMapTools(
        crossing_map, boxes_table({"mug#0": [0, 0, 0, 1, 1, 1], "sofa#0": [3, 0, 0, 4, 1, 1]}), broken
    ).region_region_dist("mug#0", "sofa#0")
    assert u["method"] == "pose_graph" and u["reachable"] is False and u["distance_m"] is None
    assert u["euclidean_m"] == pytest.approx(2.0) and "unconnected" in u["message"]


def test_tool_schemas_and_dispatch(box_map):
    schemas = tool_schemas()
    json.dumps(schemas)
    assert [s["function"]["name"] for s in schemas] == ["localize_tag", "region_region_dist", "point_region_dist"]
    for s in schemas:
        assert s["type"] == "function"
        params = s["function"]["parameters"]
        assert params["type"] == "object" and set(params["required"]) == set(params["properties"])
    assert box_map.call("region_region_dist", '{"r1": "mug#0", "r2": "sofa#0"}')["distance_m"] == pytest.approx(2.0)
    assert box_map.call("point_region_dist", {"p": [0.5, 0.5, 3], "r": "mug#0"})["distance_m"] == pytest.approx(2.0)
    assert box_map.call("localize_tag", {"tag": "sofa"})["proposals"][0]["id"] == "sofa#0"
    assert box_map.call("list_tags")["n_tags"] == 3
    assert "error" in box_map.call("fly", "{}")
    assert "error" in box_map.call("localize_tag", "{not json")
    assert "error" in box_map.call("localize_tag", {"tag": "mug", "k": 2})
    assert "error" in box_map.call("localize_tag", {})
    assert "error" in box_map.call("localize_tag", {"tag": 3})
    assert "error" in box_map.call("localize_tag", {"tag": "x" * 300})
    assert "error" in box_map.call("point_region_dist", {"p": [0, 0, [1]], "r": "mug#0"})
    assert "error" in box_map.call("point_region_dist", '{"p": [0, 0, NaN], "r": "mug#0"}')
    assert json.loads(box_map.call_json("localize_tag", {"tag": "mug"}))["found"]


def test_open_map_directory(tmp_path, crossing_map):
    artifacts.save_map(tmp_path, crossing_map)
    lazy = TagMapTools.open(tmp_path)
    assert lazy.pose_graph is None and lazy.localize_tag("mug")["proposals"][0]["votes"] == 2
    # a proposals.parquet present is used as is (here a hand-written one)
    artifacts.write_proposals(tmp_path / "proposals.parquet", boxes_table({"mug#0": [0, 0, 0, 1, 1, 1]}))
    pre = TagMapTools.open(tmp_path)
    assert pre.localize_tag("mug")["proposals"][0]["box"] == {"min": [0, 0, 0], "max": [1, 1, 1]}
    assert pre.localize_tag("sofa")["proposals"] == []
    nodes, edges = corridor_graph().to_tables()
    artifacts.write_pose_graph(tmp_path, nodes, edges)
    assert TagMapTools.open(tmp_path).pose_graph.n_nodes == 4
    assert pre.list_tags()["tags"][0] == {"tag": "coffee table", "n_viewpoints": 2}
    assert math.isfinite(TagMapTools.open(tmp_path).point_region_dist([0, 2, 0.5], "mug#0")["distance_m"])
