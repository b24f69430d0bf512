"""`tagmap ask MAP "QUERY"`: one request to a map, answered by an LLM with the map's tools, or
by the offline baseline (`--no-llm`, and whenever no LLM server is configured).

With a server (`--base-url`, TAGMAP_LLM_BASE_URL / OPENAI_BASE_URL, or [llm] base_url in
$XDG_CONFIG_HOME/tagmap/config.toml; key from TAGMAP_LLM_API_KEY or OPENAI_API_KEY) the model reads
the map's tags in the paper's prompt, calls localize_tag / region_region_dist / point_region_dist /
search_tags and sets a navigation goal; the conversation is saved as JSONL under MAP/transcripts/.
`--json` prints one object: query, answer, found, reason, candidates, suggested_tags, goal, path,
tool_calls, transcript, map_dir, run_hash, mode (docs/llm.md). When no tag of the map serves the
request, the answer says so: found false, goal null, the reason and the nearest candidates with
their scores; that is an answer, exit status 0. Exit status 3: the LLM server could not be
reached or kept failing; 2: bad input.

examples:
  tagmap ask demo_out/map "please heat up my lunch" --no-llm
  tagmap ask demo_out/map "go to the fridge" --json --start-viewpoint 000010
  tagmap ask demo_out/map "somewhere to sleep" --base-url http://127.0.0.1:8080/v1 --model qwen2.5
  tagmap ask demo_out/map "play the piano" --no-llm     # not in this map: found false, the nearest tags
"""

from __future__ import annotations

import argparse
import json
import os
import sys

EXIT_LLM_UNAVAILABLE = 3


def add_llm_arguments(p: argparse.ArgumentParser) -> None:
    from tagmap.cli._options import add_flag

    g = p.add_argument_group("LLM server (any OpenAI-compatible Chat Completions API)")
    g.add_argument("--no-llm", action="store_true", help="use the offline baseline, even if a server is configured")
    g.add_argument(
        "--preset",
        choices=("default", "paper"),
        default="default",
        help="the LLM's system prompt: default (it may answer that the map has nothing for the request) or "
        "paper (the paper's prompt as published)",
    )
    g.add_argument(
        "--base-url",
        metavar="URL",
        help="server API root, e.g. http://127.0.0.1:8080/v1 "
        "(default: TAGMAP_LLM_BASE_URL, OPENAI_BASE_URL, or the config file)",
    )
    g.add_argument(
        "--model",
        metavar="NAME",
        help="model name (default: TAGMAP_LLM_MODEL, the config file, or the server's only model)",
    )
    add_flag(
        g, "--timeout-s", "--timeout", type=float, metavar="S", help="seconds to wait for each answer (default 60)"
    )
    g.add_argument(
        "--max-retries",
        type=int,
        metavar="N",
        help="retries on 429/5xx/dropped connections, with exponential backoff (default 3)",
    )
    g.add_argument(
        "--max-steps", type=int, metavar="N", help="model requests per turn before it must answer (default 8)"
    )
    g.add_argument(
        "--transcript",
        metavar="PATH",
        help="write the conversation here (JSONL; default "
        "MAP/transcripts/, or the XDG state folder when MAP is read-only)",
    )
    s = p.add_argument_group("where the robot starts (paths to the goal begin here)")
    s.add_argument("--start", metavar="X,Y,Z", help="a point in metres (default: the first kept viewpoint)")
    s.add_argument("--start-viewpoint", metavar="ID", help="a viewpoint's camera centre")


def one_blas_thread() -> None:
    """A request is one short sentence: BLAS threads only wait on each other (three times the CPU
    time of one thread on a busy machine). One thread, unless the user set a count or numpy is
    already loaded (then it is too late)."""
    if "numpy" not in sys.modules:
        for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")


def parse_start(text: str | None):
    from tagmap.errors import InputError

    if text is None:
        return None
    try:
        xyz = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        xyz = []
    if len(xyz) != 3:
        raise InputError(f"--start {text!r}: give three numbers x,y,z in metres, e.g. --start 1.0,2.5,0.0")
    return xyz


def llm_config(args: argparse.Namespace):
    from tagmap.llm import config

    return config.resolve(args.base_url, args.model, args.timeout_s, args.max_retries, args.max_steps)


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_map_dir

    p = add_command(
        subparsers,
        "ask",
        help="ask a map for a navigation goal (LLM or offline baseline)",
        description=__doc__.split("\n\nexamples:")[0],
        epilog="examples:" + __doc__.split("examples:")[1],
    )
    add_map_dir(p, metavar="MAP")
    p.add_argument("query", metavar="QUERY", help='what the user asks, e.g. "please heat up my lunch"')
    p.add_argument("--json", action="store_true", help="print one JSON object (see above)")
    add_llm_arguments(p)
    p.set_defaults(func=run)


def answer_text(answer: str, mode: str) -> str:
    """An answer for the terminal: a model's keeps its lines (tagmap's streams escape the rest);
    the baseline's is one sentence, so a newline in it can only come from a tag name: escaped."""
    from tagmap.names import printable

    return str(answer) if mode == "llm" else printable(answer, quote=False)


def format_goal(res: dict) -> str:
    from tagmap.names import printable

    g, path = res.get("goal"), res.get("path")
    if not g:
        if res.get("found") is False:
            near = ", ".join(f"{c['tag']} ({c['score']:.2f})" for c in res.get("candidates") or [])
            return f"goal: none, not in this map ({res.get('reason')}); nearest: {near or 'none'}"
        return "goal: none set"
    what = (
        f"{printable(g['tag'], quote=False)} ({printable(g['proposal_id'], quote=False)}, {g['votes']} votes)"
        if g.get("proposal_id")
        else "a point"
    )
    x, y, z = g["point"]
    yaw = "" if g.get("yaw_rad") is None else f", facing {g['yaw_rad']:.2f} rad"
    where = f" (viewpoint {g['viewpoint_id']})" if g.get("viewpoint_id") else ""
    line = f"goal: {what}: stand at [{x:.2f}, {y:.2f}, {z:.2f}]{where}{yaw}"
    if path:
        line += f"; path {path['length_m']:.2f} m, {len(path['points'])} waypoints ({path['method']})"
    return line


def run(args: argparse.Namespace) -> int:
    one_blas_thread()
    from tagmap.llm import api
    from tagmap.llm.client import LLMUnavailable

    start = parse_start(args.start)
    config = None if args.no_llm else llm_config(args)
    try:
        res = api.ask(
            args.map_dir,
            args.query,
            no_llm=args.no_llm,
            config=config,
            start=start,
            start_viewpoint=args.start_viewpoint,
            transcript=args.transcript,
            preset=args.preset,
        )
    except LLMUnavailable as exc:
        print(f"tagmap ask: error: {exc}", file=sys.stderr)
        return EXIT_LLM_UNAVAILABLE
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(answer_text(res["answer"], res["mode"]))
    print(format_goal(res))
    if res.get("transcript"):
        print(f"transcript: {res['transcript']}", file=sys.stderr)
    return 0
