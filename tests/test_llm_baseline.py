"""The offline baseline: household requests land on the right objects; on the paper's 25 queries
it beats plain MiniLM over tag names; generic tags and what the user holds are not goals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from llm_helpers import no_network, query_map  # noqa: F401

from tagmap.grounding.baseline import Baseline
from tagmap.grounding.phrases import held_phrases
from tagmap.grounding.resolver import TagResolver
from tagmap.llm import ask
from tagmap.llm.queries import HOUSEHOLD_QUERIES, PAPER_QUERIES, evaluate, read_queries

pytestmark = pytest.mark.usefixtures("no_network")


@pytest.fixture(scope="module")
def qmap(tmp_path_factory):
    return query_map(tmp_path_factory)


def _overlaps(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return bool(np.all(a[:3] <= b[3:]) and np.all(b[:3] <= a[3:]))


@pytest.mark.parametrize("query, tags", [("go to the fridge", {"fridge"}), ("somewhere to sleep", {"bed", "bedroom"})])
def test_household_requests_land_on_the_right_objects(qmap, query, tags):
    res = ask(qmap, query, no_llm=True)
    truth = json.loads((qmap / "truth.json").read_text())["boxes"]
    goal = res["goal"]
    assert res["mode"] == "baseline" and goal["tag"] in tags and res["suggested_tags"][0] == goal["tag"]
    assert _overlaps(goal["box"], truth[goal["tag"]])  # the region is where the object really is
    assert res["path"]["length_m"] > 0 and res["path"]["method"] == "pose_graph"
    assert set(res) >= {
        "query",
        "answer",
        "suggested_tags",
        "goal",
        "path",
        "tool_calls",
        "transcript",
        "map_dir",
        "run_hash",
    }
    assert res["transcript"] is None and res["tool_calls"] >= 2


def test_baseline_beats_plain_minilm_on_the_paper_queries(qmap):
    queries = read_queries(PAPER_QUERIES)
    assert len(queries) == 25 and queries[21]["acceptable"] == ["table tennis", "table"]
    base = evaluate(qmap, queries, "baseline")
    plain = evaluate(qmap, queries, "plain")
    assert base["n_success"] >= 20 and base["n_success"] >= plain["n_success"] + 4, (
        base["n_success"],
        plain["n_success"],
    )
    held_out = evaluate(qmap, read_queries(HOUSEHOLD_QUERIES), "baseline")
    assert held_out["n_success"] >= 20


def test_generic_and_held_tags_are_not_goals():
    r = TagResolver(["floor", "phone", "charger", "sleep", "bed", "water bottle", "faucet"])
    b = Baseline(r, uses={}, generic={"floor", "sleep"})
    assert held_phrases("Take my phone and charge it") == [["phone"]]
    assert held_phrases("please refill my water bottles") == [["water", "bottle"]]
    top = b.rank("Take my phone and charge it", k=7)
    assert top[0]["tag"] == "charger" and {"held by the user"} <= set(
        next(t["why"] for t in top if t["tag"] == "phone")
    )
    assert b.rank("I want to sleep", k=1)[0]["tag"] == "bed"  # 'sleep' is a generic tag, not a place
    assert b.rank("refill my water bottle", k=1)[0]["tag"] == "faucet"
    assert "named in the request" in b.rank("go to the bed", k=1)[0]["why"]
