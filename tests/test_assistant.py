"""The assistant of issue 21: it says "not here" (baseline, CLI, LLM through the stub server, tools
and MCP words), knows every tag from the WordNet table (coverage, senses, synonyms, parts, tags
without a row), evaluates per category with the precision and recall of "not found", and answers
a fresh `ask --no-llm` on a built map (mesh and pose graph) without open3d, torch or plotly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from llm_helpers import StubServer, completion, no_network, offline_env, run_cli  # noqa: F401

from tagmap.grounding.knowledge import KNOWLEDGE_FILE, Knowledge, read_table
from tagmap.llm import ask
from tagmap.llm.synthetic import build_query_map
from tagmap.resources import data_dir

pytestmark = pytest.mark.usefixtures("no_network")
HEAVY = ("open3d", "torch", "plotly", "dash", "scipy", "pandas")


@pytest.fixture(scope="module")
def apartment(tmp_path_factory):
    """The synthetic map of the apartment vocabulary (its 34 label tags)."""
    return build_query_map(tmp_path_factory.mktemp("apt") / "map", seed=0, vocabulary="apartment")


def tagmap(*args, **env):
    return run_cli(*args, **env)


# --- "not here" ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("query", ["Thread the sewing machine", "Feed the cat", "Go to the sauna"])
def test_a_request_the_map_cannot_serve_is_answered_not_found(apartment, query):
    res = ask(apartment, query, no_llm=True)
    assert res["found"] is False and res["goal"] is None and res["path"] is None
    assert res["reason"] and len(res["candidates"]) == 5
    assert all(set(c) == {"tag", "score"} for c in res["candidates"])
    scores = [c["score"] for c in res["candidates"]]
    assert scores == sorted(scores, reverse=True)
    assert "not in this map" in res["answer"]


def test_a_servable_request_is_found_with_no_reason(apartment):
    res = ask(apartment, "Go to the sofa", no_llm=True)
    assert res["found"] is True and res["reason"] is None and res["goal"]["tag"] == "couch"
    assert res["candidates"][0] == {"tag": "couch", "score": res["candidates"][0]["score"]}


def test_the_cli_answers_not_found_with_exit_0(apartment):
    p = tagmap("ask", apartment, "Go to the sauna", "--no-llm", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["found"] is False and res["goal"] is None and "sauna" in res["reason"]
    text = tagmap("ask", apartment, "Go to the sauna", "--no-llm")
    assert text.returncode == 0 and "goal: none, not in this map (" in text.stdout
    assert "nearest: " in text.stdout.splitlines()[-1]


def test_the_llm_may_answer_not_found_through_the_stub_server(apartment):
    """The default prompt allows "not in this map" and nothing forces set_navigation_goal; an
    answer without a goal is found false, with the baseline's candidates. --preset paper keeps the
    paper's prompt."""
    with StubServer([completion("There is no sauna in this map; the nearest tags are bathroom and tub.")]) as stub:
        res = ask(apartment, "Go to the sauna", base_url=stub.base_url, transcript=False)
    body = stub.requests[0]
    assert "tool_choice" not in body and "set_navigation_goal" in [t["function"]["name"] for t in body["tools"]]
    assert "say that it is not in this map" in body["messages"][0]["content"]
    assert res["mode"] == "llm" and res["found"] is False and res["goal"] is None
    assert res["reason"] and [c["tag"] for c in res["candidates"]][:1] == [res["candidates"][0]["tag"]]
    with StubServer([completion("ok")]) as stub:
        ask(apartment, "Go to the sauna", base_url=stub.base_url, transcript=False, preset="paper")
    paper = stub.requests[0]["messages"][0]["content"]
    assert "not in this map" not in paper and "set_navigation_goal with it, and then answer briefly" in paper


def test_tool_results_use_the_same_words(apartment):
    from tagmap.tools import TagMapTools

    tools = TagMapTools.open(apartment)
    miss = tools.call("localize_tag", {"tag": "sauna"})
    assert miss["found"] is False and miss["reason"] and miss["candidates"] and len(miss["nearest_tags"]) == 5
    search = tools.call("search_tags", {"text": "Play the guitar for me", "k": 3})
    assert search["found"] is False and "guitar" in search["reason"] and len(search["results"]) == 3
    assert set(search["results"][0]) == {"tag", "score", "similarity", "n_viewpoints"}
    hit = tools.call("search_tags", {"text": "somewhere to sleep", "k": 3})
    assert hit["found"] is True and hit["reason"] is None and hit["results"][0]["tag"] == "bed"


# --- knowledge for every tag ----------------------------------------------------------------------------
def test_the_wordnet_table_covers_the_vocabularies():
    table = read_table()
    ram = [" ".join(t.lower().split()) for t in (data_dir() / "ram" / "ram_tag_list.txt").read_text().splitlines()]
    covered = sum(1 for t in ram if t in table)
    assert covered / len(ram) >= 0.8, covered
    header = KNOWLEDGE_FILE.read_text().splitlines()[3]
    assert f"RAM tags with a row: {covered} of {len(ram)}" in header
    assert (data_dir() / "LICENSE-wordnet.txt").read_text().count("WordNet 3.0 Copyright 2006 by Princeton") == 1
    k = Knowledge()
    for name in ("couch", "fridge", "toilet bowl", "dinning table", "kitchen counter", "refridgerator", "bathtub"):
        assert k.entry(name).source != "name", name  # RAM tags, their misspellings and dataset labels


@pytest.mark.parametrize(
    "tag, sense",
    [
        ("microwave", "microwave.n.02"),  # the oven, not the wave
        ("table", "table.n.02"),  # the furniture, not the data
        ("iron", "iron.n.04"),  # the smoothing iron, not the metal or the golf club
        ("plant", "plant.n.02"),  # the organism, not the factory
        ("closet", "wardrobe.n.01"),  # the furniture before the water closet
        ("dog", "dog.n.01"),  # a pet as it is, not the pawl (a device)
        ("kitchen counter", "counter.n.01"),  # a compound: a kind of its head
    ],
)
def test_the_sense_rule_prefers_what_a_home_holds(tag, sense):
    assert read_table()[tag]["sense"] == sense


def test_synonyms_kinds_and_parts_resolve_from_the_table(apartment):
    from tagmap.tools import TagMapTools

    tools = TagMapTools.open(apartment)
    for word, tag in (("wardrobe", "closet"), ("telly", "television"), ("mattress", "bed"), ("bathtub", "tub")):
        out = tools.localize_tag(word)
        assert out["found"] and out["tag"] == tag and out["requested"] == word, (word, out)


def test_the_lexicon_reaches_tags_from_request_words():
    """data/tag_lexicon.tsv: a WordNet word reaches the tags whose senses it is, a kind of, or a
    part of; inflections are undone; a word no sense of which is concrete is not a line."""
    from tagmap.grounding.lexicon import Lexicon

    lex = Lexicon()

    def reached(phrase):
        got = lex.lookup(phrase)
        return {} if got is None else {t: rel for s in got[1] for t, rel, _d, _alt in s.reaches}

    assert reached("settee")["couch"] == "kind"  # WordNet's settee is a kind of sofa
    assert reached("lounge")["couch"] == "synonym" and reached("bookcase")["shelf"] == "whole"
    assert reached("loo")["bathroom"] == "kind"  # a toilet room: a kind of another sense of bathroom
    assert lex.lookup("cupboards")[0] == "cupboard" and lex.lookup("sofas")[0] == "sofa"
    assert reached("knives")["knife"] == "synonym"  # an irregular plural (WordNet's noun.exc)
    assert lex.lookup("happiness") is None


@pytest.mark.parametrize(
    "query, tag",
    [
        ("Take me to the settee", "couch"),  # before the lexicon: the bed
        ("Where is the loo", "bathroom"),  # the couch (the apartment has no toilet tag)
        ("Find the bookcase", "bookshelf"),  # "not found"
        ("Go to the study", "office"),  # the office desk, not the room
    ],
)
def test_request_words_resolve_through_wordnet(apartment, query, tag):
    res = ask(apartment, query, no_llm=True)
    assert res["found"] and res["goal"]["tag"] == tag, (query, res["candidates"])


def test_a_tag_without_a_row_borrows_its_head_and_is_scored_on_the_same_scale():
    k = Knowledge()
    e = k.entry("kallax shelf")
    assert e.source == "borrowed:shelf" and len(e.texts) >= 1 and e.terms["shelf"] == "parent"
    assert k.entry("zzqx").texts == [] and k.entry("zzqx").source == "name"


@pytest.mark.skipif(not Path("/usr/share/wordnet/data.noun").is_file(), reason="Debian's wordnet-base not installed")
def test_the_table_is_what_the_generator_writes(tmp_path):
    out = tmp_path / "tag_knowledge.tsv"
    subprocess.run(
        [sys.executable, str(data_dir() / "make_tag_knowledge.py"), "/usr/share/wordnet", str(out)],
        check=True,
        capture_output=True,
    )
    assert out.read_text() == KNOWLEDGE_FILE.read_text()
    assert (tmp_path / "tag_lexicon.tsv").read_text() == (data_dir() / "tag_lexicon.tsv").read_text()


# --- measuring ----------------------------------------------------------------------------------------------
def test_eval_queries_reports_categories_and_the_precision_and_recall_of_not_found(apartment, tmp_path):
    f = tmp_path / "q.tsv"
    f.write_text(
        "# a header, categories, an unservable request and one the map lacks\n"
        "query\tacceptable\tcategory\n"
        "Go to the sofa\tcouch\tsynonym\n"
        "I need to take a bath\ttub|bathroom\tactivity\n"
        "Go to the sauna\tsauna\tunservable\n"
        "Feed the cat\t-\tunservable\n"
        "Iron my shirt\tiron|ironing board\tactivity\n"
    )
    p = tagmap("eval-queries", apartment, "--queries", f, "--no-llm", "--json")
    assert p.returncode == 0, p.stderr
    base = json.loads(p.stdout)["results"][0]
    rows = {r["query"]: r for r in base["queries"]}
    assert [r["servable"] for r in base["queries"]] == [True, True, False, False, False]
    assert rows["Go to the sauna"]["success"] == (not rows["Go to the sauna"]["found"])
    nf = base["not_found"]
    said = [r for r in base["queries"] if not r["found"]]
    assert nf["n_unservable"] == 3 and nf["n_answered"] == len(said)
    assert nf["n_correct"] == sum(1 for r in said if not r["servable"])
    assert nf["recall"] == round(nf["n_correct"] / 3, 4)
    assert base["categories"]["unservable"]["n_queries"] == 2
    assert sum(c["n_success"] for c in base["categories"].values()) == base["n_success"]
    text = tagmap("eval-queries", apartment, "--queries", f, "--no-llm")
    assert "per category: activity" in text.stdout and "'not found': said" in text.stdout and "recall" in text.stdout


def test_the_development_set_meets_the_ceilings_on_the_apartment(apartment):
    """A regression guard on the set the rule was tuned on (docs/llm.md gives the held-out figures)."""
    from tagmap.llm.queries import DEV_QUERIES, evaluate, read_queries

    r = evaluate(apartment, read_queries(DEV_QUERIES), "baseline")
    rows = r["queries"]
    servable = [x for x in rows if x["servable"]]
    unservable = [x for x in rows if x["category"] == "unservable"]
    assert sum(not x["found"] for x in servable) <= 0.05 * len(servable)
    assert sum(not x["found"] for x in unservable) >= 0.75 * len(unservable)
    assert sum(x["success"] for x in servable) >= 0.75 * len(servable)


# --- the one-second path ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def built_map(tmp_path_factory):
    """A real build of a small procedural apartment: mesh.ply, pose graph, proposals."""
    from pipeline_helpers import procedural_scene

    from tagmap.driver import build_map
    from tagmap.stages.options import BuildOptions

    root = tmp_path_factory.mktemp("built")
    scene = procedural_scene(root / "scene", seed=2, n_rooms=2, n_frames=12)
    out = build_map(scene, root / "map", BuildOptions.from_flat(tagger_threads=1))
    assert (out / "mesh.ply").is_file() and (out / "pose_graph_nodes.parquet").is_file()
    return out


def test_ask_no_llm_on_a_built_map_imports_no_open3d_torch_or_plotly(built_map):
    from tagmap.mapdir import artifacts

    tag = next(t for t in artifacts.load_map(built_map).tag_counts() if t not in ("kitchen", "bedroom", "living room"))
    args = ["ask", str(built_map), f"go to the {tag}", "--no-llm", "--json"]
    code = (
        "import json, sys, io, contextlib\nfrom tagmap.cli import main\nbuf = io.StringIO()\n"
        f"with contextlib.redirect_stdout(buf):\n    rc = main({args!r})\n"
        f"print(json.dumps([rc, json.loads(buf.getvalue()), [m for m in {HEAVY!r} if m in sys.modules]]))\n"
    )
    for _ in range(2):  # the first run fills the map's caches; the second is the steady state
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=offline_env(), timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        rc, res, loaded = json.loads(p.stdout.strip().splitlines()[-1])
        assert rc == 0 and loaded == [], loaded
        assert res["found"] and res["goal"]["tag"] == tag and res["goal"]["method"] == "pose_graph"
    assert list((built_map / "cache").glob("mesh_checked-*.json"))  # the goal was tested against the mesh


def test_the_numpy_goal_is_the_open3d_goal_on_the_built_map(built_map):
    from tagmap.mesh import read_mesh
    from tagmap.posegraph import PoseGraph
    from tagmap.tools import TagMapTools

    tools = TagMapTools.open(built_map)
    nodes, edges = PoseGraph.load(built_map).to_tables()
    with_open3d = PoseGraph.from_tables(nodes, edges, mesh=read_mesh(built_map / "mesh.ply"))
    assert with_open3d.tester.mesh is not None
    for tag in tools.tag_map.unique_tags():
        for p in tools.proposals_of(tag):
            box = [p["xmin"], p["ymin"], p["zmin"], p["xmax"], p["ymax"], p["zmax"]]
            assert tools.pose_graph.entry(box) == with_open3d.entry(box), p["proposal_id"]
