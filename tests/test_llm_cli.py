"""`tagmap ask` / `eval-queries` as a newcomer runs them, the server configuration's precedence,
the prompt's length budget, light CLI imports, and the network guard itself."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest
from llm_helpers import NetworkUsed, no_network, offline_env, query_map, run_cli  # noqa: F401

from tagmap.llm import config as llm_config
from tagmap.llm.prompt import system_prompt

pytestmark = pytest.mark.usefixtures("no_network")


@pytest.fixture(scope="module")
def qmap(tmp_path_factory):
    return query_map(tmp_path_factory)


def tagmap(*args, **env):
    return run_cli(*args, timeout=180, **env)


def test_ask_without_a_server_runs_the_baseline_and_says_so(qmap, tmp_path):
    p = tagmap("ask", qmap, "please heat up my lunch", "--json", XDG_CONFIG_HOME=str(tmp_path))
    assert p.returncode == 0, p.stderr
    assert "no LLM server configured" in p.stderr and "--no-llm" in p.stderr
    res = json.loads(p.stdout)
    assert list(res) == [
        "query",
        "answer",
        "found",
        "reason",
        "candidates",
        "suggested_tags",
        "goal",
        "path",
        "tool_calls",
        "transcript",
        "map_dir",
        "run_hash",
        "mode",
    ]
    assert res["goal"]["tag"] == "microwave" and res["mode"] == "baseline" and res["transcript"] is None
    assert res["found"] is True and res["reason"] is None and res["candidates"][0]["tag"] == "microwave"
    assert set(res["goal"]) == {"tag", "proposal_id", "box", "votes", "point", "viewpoint_id", "yaw_rad", "method"}
    assert set(res["path"]) >= {"length_m", "points"}
    q = tagmap("ask", qmap, "go to the fridge", "--no-llm", "--start", "1,1,1.3", "--transcript", tmp_path / "b.jsonl")
    assert q.returncode == 0 and q.stderr.strip().startswith("transcript:") and "no LLM" not in q.stderr
    assert q.stdout.splitlines()[1].startswith("goal: fridge (fridge#0")
    assert json.loads((tmp_path / "b.jsonl").read_text().splitlines()[-1])["goal"]["tag"] == "fridge"


@pytest.mark.parametrize(
    "args, words",
    [
        (["ask", "/nonexistent/map", "hi", "--no-llm"], "not a map directory"),
        (["ask", "{map}", "   ", "--no-llm"], "the query is empty"),
        (["ask", "{map}", "hi", "--start", "1,x,3"], "--start '1,x,3'"),
        (["ask", "{map}", "hi", "--base-url", "ftp://x"], "give an http(s) URL"),
        (["eval-queries", "{map}", "--queries", "/nonexistent.tsv"], "queries file not found"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(qmap, args, words):
    p = tagmap(*[a.replace("{map}", str(qmap)) for a in args])
    assert p.returncode == 2 and words in p.stderr and "Traceback" not in p.stderr
    assert len([ln for ln in p.stderr.splitlines() if ln.startswith("tagmap ")]) == 1


def test_eval_queries_reports_baseline_and_plain_minilm(qmap):
    p = tagmap("eval-queries", qmap, "--no-llm", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    base, plain = out["results"]
    assert base["method"] == "baseline" and plain["method"] == "plain" and base["n_queries"] == 25
    assert base["success_rate"] > 0.76 > plain["success_rate"]
    row = base["queries"][0]
    assert row["query"] == "Please heat up my lunch" and row["entity"] == "microwave" and row["success"]
    assert row["goal"] == "microwave#0" and row["in_map"] and row["acceptable"]


def test_server_configuration_precedence(tmp_path):
    f = tmp_path / "config.toml"
    f.write_text('[llm]\nbase_url = "http://file-host:1/v1"\nmodel = "file-model"\napi_key_env = "MY_KEY"\n')
    assert llm_config.resolve(env={"OPENAI_API_KEY": "sk-x"}, file=tmp_path / "none.toml") is None  # a key alone
    c = llm_config.resolve(env={"MY_KEY": "k-file"}, file=f)
    assert (c.base_url, c.model, c.api_key) == ("http://file-host:1/v1", "file-model", "k-file")
    c = llm_config.resolve(
        env={
            "OPENAI_BASE_URL": "http://env-host:2/v1",
            "TAGMAP_LLM_MODEL": "env-model",
            "TAGMAP_LLM_API_KEY": "k-env",
            "MY_KEY": "k-file",
        },
        file=f,
    )
    assert (c.base_url, c.model, c.api_key) == ("http://env-host:2/v1", "env-model", "k-env")
    assert c.sources == {"base_url": "$OPENAI_BASE_URL", "model": "$TAGMAP_LLM_MODEL"} | {
        k: v for k, v in c.sources.items() if k not in ("base_url", "model")
    }
    c = llm_config.resolve(
        "http://flag-host:3/v1", "flag-model", env={"TAGMAP_LLM_BASE_URL": "http://env-host:2/v1"}, file=f
    )
    assert (c.base_url, c.model) == ("http://flag-host:3/v1", "flag-model") and c.api_key == llm_config.NO_KEY
    assert "k-" not in repr(c) and "user:pw" not in json.dumps(
        llm_config.resolve("http://user:pw@h:4/v1?key=1", env={}, file=f).public()
    )
    f.write_text("[llm\n")
    with pytest.raises(Exception, match="not valid TOML"):
        llm_config.resolve(env={}, file=f)


def test_prompt_budget_for_large_vocabularies(shared_data):
    tags = (shared_data / "ram-vocabulary" / "ram_tag_list.txt").read_text().splitlines()
    p = system_prompt(tags)
    listed = [ln for ln in p.splitlines() if ln.split(" - ")[0].isdigit()]
    assert 100 < len(listed) < len(tags) and listed[0] == f"0 - {tags[0]}"
    assert "search_tags" in p and f"The map has {len(tags)} tags" in p and len(p) < 16_000
    small = system_prompt(["fridge", "couch"])
    assert small.rstrip().endswith("0 - fridge\n1 - couch") and "are listed" not in small
    assert "confidence level" in small and "suggest tags which may be related" in small


def test_building_the_parser_imports_no_llm_packages():
    code = (
        "import sys; from tagmap.cli import build_parser; build_parser(); "
        "print([m for m in ('openai', 'mcp', 'tokenizers', 'safetensors', 'tagmap.llm.client') if m in sys.modules])"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=offline_env(), timeout=120)
    assert p.stdout.strip() == "[]", p.stdout + p.stderr
    for cmd in ("ask", "chat", "mcp", "eval-queries"):
        h = tagmap(cmd, "--help")
        assert h.returncode == 0 and "examples:" in h.stdout and f"tagmap {cmd} " in h.stdout


def test_the_network_guard_refuses_outside_addresses(no_network):  # noqa: F811 (the fixture, by name)
    s = socket.socket()
    try:
        with pytest.raises(NetworkUsed):
            s.connect(("192.0.2.1", 80))  # TEST-NET-1: never reached
    finally:
        s.close()
    no_network.clear()  # the attempt was the point of this test


def test_localize_names_the_nearest_tags_by_meaning(qmap):
    """`tagmap localize` resolves like the tools (trust item 2): 'sofa' snaps to the map's 'couch'
    (cosine 0.86, above the threshold) and says so; a tag like nothing in the map is refused with
    the nearest tags by meaning."""
    p = tagmap("localize", qmap, "sofa")
    assert p.returncode == 0 and "used the nearest by meaning, 'couch' (cosine 0.86)" in p.stderr
    assert p.stdout.startswith("# couch:")
    p = tagmap("localize", qmap, "zzqx vvbn")
    assert p.returncode == 2 and "nearest tags by meaning: " in p.stderr
    assert p.stderr.strip().split("nearest tags by meaning: ")[1]
