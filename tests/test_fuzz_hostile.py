"""A seeded fuzz pass over the hostile surfaces (issue 20): maps another tool wrote (random names
of controls, markup, maths, quotes and whitespace; random manifests), tool calls with such names
and far points, and an OpenAI-compatible server answering random bodies over real HTTP.

Each family counts what it tried, what was served, what was refused in one line (or stopped at a
bound) and the tracebacks, which must be 0; everything the commands print must be escaped.
``pytest -s`` prints the counts (docs/verify.md, "Hostile inputs"); ``TAGMAP_FUZZ_SCALE=5`` runs
five times as many cases. The CI pass takes well under 60 s.
"""

from __future__ import annotations

import gzip
import json
import os
import random
import time
import traceback
from collections import Counter

import pytest
from hostile_maps import terminal_clean, write_foreign_map
from llm_helpers import Reply, StubServer, call, completion, no_network  # noqa: F401

from tagmap.cli import main
from tagmap.errors import TagmapError
from tagmap.llm import config as llm_config
from tagmap.llm.client import ChatSession, LLMUnavailable
from tagmap.llm.prompt import system_prompt
from tagmap.tools import TagMapTools

SCALE = max(1, int(os.environ.get("TAGMAP_FUZZ_SCALE", "1")))
PIECES = [
    "chair", "table", "a", " ", "   ", "\t", "\n", "\r", "\r\n", "\x1b[31m", "\x1b]0;title\x07", "\x07", "\x00",
    "\x7f", "\x85", "\x9b", "\u202e", "\u2066", "\u200f", "\u00a0", "\u2028", "<", ">", "</script>", "<!--", "-->",
    "<a href='https://evil.example/'>", "<b>", "&amp;", "&", "$", "$x^$", "$\\frac{1}{0}$", "#", "#0", '"', "'",
    "\\", "\\n", "caf\u00e9", "\U0001fa91", "%s", "{}", "null", "..", "/", "~",
]  # fmt: skip


def hostile_name(rng: random.Random) -> str:
    if rng.random() < 0.05:
        return rng.choice(PIECES) * rng.randrange(100, 400)
    return "".join(rng.choice(PIECES) for _ in range(rng.randrange(1, 7)))


def random_json(rng: random.Random, depth: int = 0):
    k = rng.randrange(9 if depth < 4 else 6)
    if k == 0:
        return None
    if k == 1:
        return rng.choice([True, False])
    if k == 2:
        return rng.choice([0, -1, 1.5, 10**30, 1e308])
    if k == 3:
        return hostile_name(rng)
    if k == 4:
        return rng.choice(["1.0", "2.0", "99.0", "x", "", "1"])
    if k == 5:
        return []
    if k == 6:
        return [random_json(rng, depth + 1) for _ in range(rng.randrange(4))]
    keys = ["schema_version", "files", "run_hash", "conventions", "world_up", "vector", "parameters", "proposals",
            "scene", "scene_dir", "tagger", "sha256", "bytes", hostile_name(rng)]  # fmt: skip
    return {rng.choice(keys): random_json(rng, depth + 1) for _ in range(rng.randrange(1, 5))}


def random_manifest(rng: random.Random) -> str | None:
    r = rng.random()
    if r < 0.3:
        return None
    if r < 0.4:
        return rng.choice(["[" * 50_000 + "]" * 50_000, "{", "", "\ufeff{}", '{"a": 1}{'])
    return json.dumps(random_json(rng))


def _run(argv) -> tuple[int | None, str, str, str | None]:
    """``tagmap ARGV`` in this process: (exit code, stdout, stderr, traceback or None)."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in argv])
            except SystemExit as exc:  # argparse's one line (a tag starting with '-' is read as a flag)
                code = int(exc.code or 0)
    except Exception:  # noqa: BLE001 - what the fuzz counts
        return None, out.getvalue(), err.getvalue(), traceback.format_exc()
    return code, out.getvalue(), err.getvalue(), None


def test_fuzz_maps_from_elsewhere(tmp_path):
    rng = random.Random(2020)
    counts: Counter = Counter()
    failures: list[str] = []
    n_maps = 16 * SCALE
    for m in range(n_maps):
        tags = list(dict.fromkeys(hostile_name(rng) for _ in range(rng.randrange(1, 8))))
        manifest = random_manifest(rng)
        d = write_foreign_map(tmp_path / f"m{m}", tags=tags, proposals=rng.random() < 0.7)
        if manifest is not None:
            (d / "manifest.json").write_text(manifest, encoding="utf-8")
        some = rng.choice(tags)
        commands = [
            ["tags", d],
            ["localize", d, some if rng.random() < 0.7 else hostile_name(rng)],
            ["verify", d],
            ["info", d],
            ["find", d, some],
            ["ask", d, hostile_name(rng) + " please", "--no-llm"],
        ]
        if m % 4 == 0:
            commands.append(["view", d, "-o", tmp_path / f"v{m}.html", "--max-triangles", "0"])
        if m % 4 == 1:
            commands.append(["topdown", d, "-o", tmp_path / f"t{m}.png", "--tag", some])
        if m % 4 == 2:
            commands.append(["export", d, "--format", "glb", "-o", tmp_path / f"e{m}.glb", "--tag", some])
        for argv in commands:
            counts["tried"] += 1
            code, out, err, tb = _run(argv)
            if tb is not None:
                counts["tracebacks"] += 1
                failures.append(f"{argv[0]} {tags!r} {manifest!r:.80}:\n{tb}")
                continue
            if not terminal_clean(out + err):
                failures.append(f"{argv[0]} printed a control character: {(out + err)[:300]!r}")
            errors = [ln for ln in err.splitlines() if ": error: " in ln]
            if code == 0:
                counts["served"] += 1
            elif code == 2 and len(errors) == 1:
                counts["refused in one line"] += 1
            elif argv[0] == "verify" and code == 1:
                counts["verify: failed checks listed"] += 1
            else:
                failures.append(f"{argv[0]} exit {code}, {len(errors)} error lines: {err[-500:]!r}")
    code, out, err, tb = _run(["catalog", tmp_path, "-o", tmp_path / "catalog.parquet"])
    counts["tried"] += 1
    assert tb is None and code == 0 and terminal_clean(out + err), (tb, err[-2000:])
    counts["served"] += 1
    print(f"\nfuzz maps: {n_maps} maps, {dict(counts)}")
    assert not failures, "\n".join(failures[:5])
    assert counts["served"] > 0 and counts["refused in one line"] > 0


def test_fuzz_tool_calls_with_hostile_names_and_points(tmp_path):
    rng = random.Random(2021)
    tags = list(dict.fromkeys(hostile_name(rng) for _ in range(12)))
    tools = TagMapTools.open(write_foreign_map(tmp_path / "map", tags=tags))
    counts: Counter = Counter()

    def pick() -> str:
        return rng.choice(tags) if rng.random() < 0.6 else hostile_name(rng)

    def region() -> str:
        return pick() + rng.choice(["#0", "#1", "", "#x"])

    for _ in range(400 * SCALE):
        name = rng.choice(["localize_tag", "set_navigation_goal", "point_region_dist", "region_region_dist"])
        far = [rng.choice([0.0, 1.0, 3.5, -4.0, 999.0, 1e7, float("nan")]) for _ in range(3)]
        if name == "localize_tag":
            args: dict = {"tag": pick()}
        elif name == "set_navigation_goal":
            args = {"target": far if rng.random() < 0.5 else region()}
        elif name == "point_region_dist":
            args = {"p": far, "r": region()}
        else:
            args = {"r1": region(), "r2": region()}
        counts["tried"] += 1
        result = tools.call(name, json.dumps(args))  # as the API delivers them (NaN as JSON's NaN)
        text = tools.result_json(result)
        json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
        if result.get("error") or result.get("found") is False:
            counts["refused"] += 1
        else:
            counts["served"] += 1
        goal = result.get("goal") if name == "set_navigation_goal" else None
        if goal and goal.get("tag") is None:
            assert 0 <= goal["moved_m"] <= 2.0 + float(sum(tools.bounds()[1] - tools.bounds()[0])) + 1e-6
    print(f"\nfuzz tool calls: {dict(counts)}, 0 exceptions")
    assert counts["served"] > 0 and counts["refused"] > 0


def _random_reply(rng: random.Random):
    k = rng.randrange(10)
    if k == 0:
        return Reply(raw=bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200))), content_type="text/html")
    if k == 1:
        return Reply(raw=json.dumps(random_json(rng)).encode())
    if k == 2:
        return Reply(status=rng.choice([400, 404, 500, 503]))
    if k == 3:
        return Reply(raw=gzip.compress(json.dumps(completion("z" * rng.choice([10, 2_000_000]))).encode()),
                     headers={"Content-Encoding": "gzip"})  # fmt: skip
    content = rng.choice([{"a": 1}, [1], 5]) if rng.random() < 0.15 else rng.choice([None, "", hostile_name(rng)])
    msg: dict = {"role": "assistant", "content": content}
    if k >= 5:
        n = rng.choice([0, 1, 3, 17, 40])
        calls = []
        for i in range(n):
            name = rng.choice(["localize_tag", "set_navigation_goal", "search_tags", hostile_name(rng)])
            args = rng.choice([{"tag": hostile_name(rng)}, {"target": [999.0, 0, 0]}, {"text": "x" * 70_000}, "{"])
            c = call(rng.choice([f"c{i}", hostile_name(rng)]), name, args)
            if rng.random() < 0.1:
                c = rng.choice([7, None, {"id": "x"}, {"function": "f"}])
            calls.append(c)
        msg["tool_calls"] = rng.choice(["notalist", {"a": 1}]) if rng.random() < 0.15 else calls
    body = {"id": "x", "object": "chat.completion", "created": 1, "model": "m",
            "choices": [{"index": 0, "message": msg, "finish_reason": "stop"}]}  # fmt: skip
    if rng.random() < 0.1:
        body = {**body, "choices": rng.choice([[], None, "x", [None]])}
    return body


@pytest.mark.usefixtures("no_network")
def test_fuzz_server_replies(tmp_path):
    rng = random.Random(2022)
    tags = list(dict.fromkeys(hostile_name(rng) for _ in range(10))) + ["fridge"]
    tools = TagMapTools.open(write_foreign_map(tmp_path / "map", tags=tags))
    prompt = system_prompt(tools.resolver.tags)
    assert "\x1b" not in prompt and "\u202e" not in prompt
    counts: Counter = Counter()
    t0 = time.perf_counter()
    n = 80 * SCALE
    steps = [_random_reply(rng) for _ in range(n)]
    with StubServer(steps + [completion("done")] * (8 * n)) as stub:
        cfg = llm_config.resolve(stub.base_url, "m", max_retries=0, max_steps=2, timeout_s=10, env={})
        for _ in range(n):
            session = ChatSession(tools, cfg, prompt)
            counts["tried"] += 1
            try:
                turn = session.ask(hostile_name(rng))
            except LLMUnavailable as exc:
                assert "\n" not in str(exc) and terminal_clean(str(exc)), str(exc)
                counts["refused in one line (exit 3)"] += 1
                continue
            except TagmapError as exc:  # pragma: no cover - would be a bad-input line
                pytest.fail(f"unexpected TagmapError {exc}")
            assert isinstance(turn.answer, str) and turn.tool_calls <= cfg.max_tool_calls * (cfg.max_steps + 1)
            if turn.stopped == "limit":
                counts["stopped at a bound"] += 1
            else:
                counts["served"] += 1
            ids = [c["id"] for m in session.messages if m["role"] == "assistant" for c in m.get("tool_calls") or []]
            assert ids == [m["tool_call_id"] for m in session.messages if m["role"] == "tool"]
    took = time.perf_counter() - t0
    print(f"\nfuzz server replies: {dict(counts)}, 0 tracebacks, {took:.1f} s")
    assert counts["refused in one line (exit 3)"] > 0 and counts["served"] > 0 and counts["stopped at a bound"] > 0
