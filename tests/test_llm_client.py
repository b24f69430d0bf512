"""The Chat Completions loop, driven by the real ``openai`` client against a stub OpenAI-compatible
server on 127.0.0.1: scripted tool calls on a real map directory, malformed calls, retries,
timeouts, step limits, transcripts without the key."""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import pytest
from llm_helpers import Reply, StubServer, call, completion, free_port, no_network, offline_env, query_map  # noqa: F401

from tagmap.llm import ask
from tagmap.llm.client import LLMUnavailable
from tagmap.llm.transcript import read as read_transcript
from tagmap.tools import TagMapTools

pytestmark = pytest.mark.usefixtures("no_network")
KEY = "sk-test-SECRET-0123456789"


@pytest.fixture(scope="module")
def qmap(tmp_path_factory):
    return query_map(tmp_path_factory)


def tool_messages(body: dict) -> dict[str, dict]:
    return {m["tool_call_id"]: json.loads(m["content"]) for m in body["messages"] if m["role"] == "tool"}


def test_scripted_tool_turns_run_on_the_map_and_results_go_back_in_the_right_messages(qmap, tmp_path):
    direct = TagMapTools.open(qmap)
    seen: dict = {}

    def step2(body):
        # the assistant message that carried the calls went back with "content": "" (llama.cpp needs it)
        asst = [m for m in body["messages"] if m["role"] == "assistant"]
        assert asst[-1]["content"] == "" and [c["id"] for c in asst[-1]["tool_calls"]] == ["call_a", "call_b"]
        results = tool_messages(body)
        assert results["call_a"] == direct.localize_tag("fridge")  # computed on the real map
        assert results["call_b"] == direct.localize_tag("kitchen")
        seen["fridge"] = results["call_a"]["proposals"][0]["id"]
        seen["kitchen"] = results["call_b"]["proposals"][0]["id"]
        return completion(
            tool_calls=[call("call_c", "region_region_dist", {"r1": seen["fridge"], "r2": seen["kitchen"]})]
        )

    def step3(body):
        d = tool_messages(body)["call_c"]
        assert d == direct.region_region_dist(seen["fridge"], seen["kitchen"])
        assert d["method"] == "pose_graph" and d["distance_m"] is not None
        return completion(tool_calls=[call("call_d", "set_navigation_goal", {"target": seen["fridge"]})])

    def step4(body):
        g = tool_messages(body)["call_d"]
        assert g["found"] and g["goal"]["proposal_id"] == seen["fridge"]
        return completion("The fridge (fridge#0, high confidence) is the goal; going there now.")

    def step1(body):
        system = body["messages"][0]
        assert system["role"] == "system" and "You are a helpful robot assistant." in system["content"]
        assert "- fridge\n" in system["content"] and body["messages"][1] == {
            "role": "user",
            "content": "get me a cold drink",
        }
        assert {t["function"]["name"] for t in body["tools"]} == {
            "localize_tag",
            "region_region_dist",
            "point_region_dist",
            "search_tags",
            "set_navigation_goal",
        }
        return completion(
            tool_calls=[
                call("call_a", "localize_tag", {"tag": "fridge"}),
                call("call_b", "localize_tag", {"tag": "kitchen"}),
            ]
        )

    transcript = tmp_path / "t.jsonl"
    with StubServer([step1, step2, step3, step4]) as stub:
        res = ask(
            qmap,
            "get me a cold drink",
            base_url=stub.base_url,
            model="stub-model",
            api_key=KEY,
            transcript=transcript,
            start_viewpoint="v0000",
        )
    assert len(stub.requests) == 4 and not stub.steps
    assert all(r["model"] == "stub-model" for r in stub.requests)
    assert stub.headers[0]["authorization"] == f"Bearer {KEY}"  # the key goes to the server only
    assert res["answer"].startswith("The fridge") and res["tool_calls"] == 4 and res["mode"] == "llm"
    assert res["suggested_tags"] == ["fridge", "kitchen"]
    direct.set_start(viewpoint_id="v0000")
    want = direct.navigation_goal(seen["fridge"])
    assert res["goal"] == want["goal"] and res["path"] == want["path"]
    assert res["goal"]["viewpoint_id"] and isinstance(res["goal"]["yaw_rad"], float) and len(res["goal"]["box"]) == 6
    assert res["path"]["points"][0] == res["path"]["start"] and res["path"]["points"][-1] == res["goal"]["point"]
    assert res["transcript"] == str(transcript) and res["map_dir"] == str(qmap.resolve())
    text = transcript.read_text()
    assert KEY not in text
    recs = read_transcript(transcript)
    assert recs[0]["type"] == "session" and recs[0]["server"]["api_key"] == "set"
    msgs = [r["message"] for r in recs if r["type"] == "message"]
    assert [m["role"] for m in msgs] == [
        "system",
        "user",
        "assistant",
        "tool",
        "tool",
        "assistant",
        "tool",
        "assistant",
        "tool",
        "assistant",
    ]
    assert recs[-1]["type"] == "result" and recs[-1]["goal"] == res["goal"]


def test_malformed_tool_calls_come_back_as_errors_and_the_turn_goes_on(qmap):
    deep = {"target": [[[[[1.0]]]]]}
    bad = [
        call("c1", "fly_to_the_moon", {}),
        call("c2", "localize_tag", "{not json"),
        call("c3", "localize_tag", {"tag": 5}),
        call("c4", "point_region_dist", {"p": [1, 2], "r": "fridge#0"}),
        call("c5", "set_navigation_goal", deep),
        call("c6", "localize_tag", {"tag": "fridge", "x": 1}),
        call("c7", "localize_tag", {"tag": "y" * 5000}),
    ]
    errors = {}

    def step2(body):
        errors.update(tool_messages(body))
        return completion("Sorry, those calls were malformed.")

    with StubServer([completion(tool_calls=bad), step2]) as stub:
        res = ask(qmap, "go", base_url=stub.base_url, model="stub-model", transcript=False)
    assert res["tool_calls"] == 7 and res["goal"] is None and res["answer"].startswith("Sorry")
    assert set(errors) == {f"c{i}" for i in range(1, 8)}
    assert all(set(e) == {"error"} for e in errors.values()), errors
    assert "unknown tool" in errors["c1"]["error"] and "not valid JSON" in errors["c2"]["error"]
    assert "must be a string" in errors["c3"]["error"] and "3 items" in errors["c4"]["error"]
    assert "nested" in errors["c5"]["error"] and "unexpected ['x']" in errors["c6"]["error"]
    assert "at most" in errors["c7"]["error"]


def test_http_500_then_success_is_retried(qmap, caplog):
    caplog.set_level(logging.INFO, logger="tagmap")
    with StubServer([Reply(status=500), completion("Hello.")]) as stub:
        res = ask(qmap, "hi", base_url=stub.base_url, model="stub-model", max_retries=2, transcript=False)
    assert res["answer"] == "Hello." and len(stub.requests) == 2
    assert any("Retrying request" in r.getMessage() for r in caplog.records)


def test_a_server_that_keeps_failing_ends_with_one_error(qmap):
    with StubServer([Reply(status=503)] * 3) as stub, pytest.raises(LLMUnavailable, match=r"HTTP 503 after 3 tries"):
        ask(qmap, "hi", base_url=stub.base_url, model="stub-model", max_retries=2, transcript=False)
    assert len(stub.requests) == 3


def test_step_limit_asks_for_an_answer_without_tools(qmap):
    loop = [completion(tool_calls=[call(f"c{i}", "localize_tag", {"tag": "fridge"})]) for i in range(3)]
    with StubServer(loop) as stub:
        res = ask(qmap, "go", base_url=stub.base_url, model="stub-model", max_steps=2, transcript=False)
    assert res["stopped"] == "step_limit" and "stopped after 2 steps" in res["answer"]
    assert [r.get("tool_choice") for r in stub.requests] == [None, None, "none"]


def test_the_only_model_of_a_server_is_used_when_none_is_configured(qmap):
    with StubServer([completion("ok")], models=["qwen-only"]) as stub:
        ask(qmap, "hi", base_url=stub.base_url, transcript=False)
    assert stub.requests[0]["model"] == "qwen-only"


def _cli(args, **env):
    return subprocess.run(
        [sys.executable, "-c", "import sys; from tagmap.cli import main; sys.exit(main())", *args],
        capture_output=True,
        text=True,
        env=offline_env(**env),
        timeout=120,
    )


def test_a_server_that_never_answers_times_out_with_one_clear_line(qmap):
    with StubServer([Reply(hang_s=30)]) as stub:
        p = _cli(
            [
                "ask",
                str(qmap),
                "go to the fridge",
                "--base-url",
                stub.base_url,
                "--model",
                "m",
                "--timeout",
                "1",
                "--max-retries",
                "0",
            ],
            OPENAI_API_KEY=KEY,
        )
    assert p.returncode == 3, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tagmap ask: error: the LLM server at") and "within 1 s" in lines[0]
    assert KEY not in p.stderr and "Traceback" not in p.stderr and p.stdout == ""


def test_an_unreachable_server_is_one_line_and_exit_3(qmap):
    p = _cli(
        [
            "ask",
            str(qmap),
            "hi",
            "--base-url",
            f"http://127.0.0.1:{free_port()}/v1",
            "--model",
            "m",
            "--max-retries",
            "0",
        ],
        TAGMAP_LLM_API_KEY=KEY,
    )
    assert p.returncode == 3
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the LLM server at http://127.0.0.1:" in lines[0] and KEY not in p.stderr


def test_chat_follow_ups_share_the_conversation(qmap, tmp_path):
    def second(body):
        users = [m["content"] for m in body["messages"] if m["role"] == "user"]
        assert users == ["where is the fridge?", "and the couch?"]  # the first turn is still there
        return completion("The couch is in the living room.")

    with StubServer([completion("Probably in the kitchen."), second]) as stub:
        p = subprocess.run(
            [
                sys.executable,
                "-c",
                "import sys; from tagmap.cli import main; sys.exit(main())",
                "chat",
                str(qmap),
                "--base-url",
                stub.base_url,
                "--model",
                "m",
                "--transcript",
                str(tmp_path / "chat.jsonl"),
            ],
            input="where is the fridge?\n/goal\nand the couch?\n/tags 3\n/quit\n",
            capture_output=True,
            text=True,
            env=offline_env(OPENAI_API_KEY=KEY),
            timeout=120,
        )
    assert p.returncode == 0, p.stderr
    out = p.stdout.splitlines()
    assert out[0] == "Probably in the kitchen." and out[1] == "goal: none set"
    assert out[2] == "The couch is in the living room." and out[3].startswith("wall (")
    assert KEY not in (tmp_path / "chat.jsonl").read_text()
