"""`tagmap chat MAP`: talk with an LLM about a map, turn after turn (follow-ups build on earlier
turns; the model may ask you to clarify). Lines starting with / are commands: /tags (the map's
most-seen tags), /goal (the navigation goal set so far), /help, /quit (or Ctrl-D). Readline
history is kept in $XDG_STATE_HOME/tagmap/chat_history. The server is configured as for
`tagmap ask` (--base-url, TAGMAP_LLM_BASE_URL / OPENAI_BASE_URL, or the config file); without
one (or with --no-llm) each line is answered by the offline baseline. The conversation is saved
as JSONL under MAP/transcripts/ (or --transcript PATH).

examples:
  tagmap chat demo_out/map --base-url http://127.0.0.1:8080/v1
  tagmap chat demo_out/map --no-llm
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

HELP = "commands: /tags [N]  /goal  /help  /quit"


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_map_dir
    from tagmap.cli.ask import add_llm_arguments

    p = add_command(
        subparsers,
        "chat",
        help="interactive LLM chat over a map (goals, follow-ups, /tags /goal /quit)",
        description=__doc__.split("\n\nexamples:")[0],
        epilog="examples:" + __doc__.split("examples:")[1],
    )
    add_map_dir(p, metavar="MAP")
    add_llm_arguments(p)
    p.set_defaults(func=run)


def _history_file() -> Path:
    base = os.environ.get("XDG_STATE_HOME")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".local" / "state"
    return root / "tagmap" / "chat_history"


def _readline():
    try:
        import readline
    except ImportError:  # pragma: no cover - not on every platform
        return None
    hist = _history_file()
    try:
        hist.parent.mkdir(parents=True, exist_ok=True)
        if hist.exists():
            readline.read_history_file(hist)
    except OSError:
        pass
    return readline, hist


def run(args: argparse.Namespace) -> int:
    from tagmap.cli.ask import answer_text, format_goal, llm_config, one_blas_thread, parse_start

    one_blas_thread()
    from tagmap.llm import api
    from tagmap.llm.client import ChatSession, LLMUnavailable
    from tagmap.llm.prompt import system_prompt
    from tagmap.llm.transcript import Transcript, default_path
    from tagmap.names import printable

    tools = api.open_tools(args.map_dir)
    tools.set_start(parse_start(args.start), args.start_viewpoint)
    config = None if args.no_llm else llm_config(args)
    if config is None and not args.no_llm:
        print(f"tagmap: {api.no_server_note()}", file=sys.stderr)
    session = None
    transcript = None
    if config is not None:
        path = Path(args.transcript) if args.transcript else default_path(args.map_dir, "chat")
        transcript = Transcript(path, [config.api_key])
        transcript.write(
            "session",
            map_dir=str(Path(args.map_dir)),
            run_hash=api.run_hash(args.map_dir),
            mode="chat",
            server=config.public(),
        )
        session = ChatSession(tools, config, system_prompt(tools.resolver.tags, preset=args.preset), transcript)
        api.pick_model(session)
    interactive = sys.stdin.isatty()
    rl = _readline() if interactive else None
    if interactive:
        mode = f"model {config.model} at {config.public()['base_url']}" if config else "offline baseline"
        print(f"tagmap chat: {len(tools.tag_map)} tags, {mode}. {HELP}", file=sys.stderr)
    try:
        while True:
            try:
                line = input("you> " if interactive else "")
            except EOFError:
                break
            line = line.strip()
            if not line:
                continue
            if line.startswith("/"):
                cmd, _, rest = line.partition(" ")
                if cmd in ("/quit", "/exit", "/q"):
                    break
                if cmd == "/help":
                    print(HELP)
                elif cmd == "/tags":
                    n = int(rest) if rest.strip().isdigit() else 30
                    counts = tools.tag_map.tag_counts()
                    print(
                        ", ".join(f"{printable(t, quote=False)} ({c})" for t, c in list(counts.items())[:n])
                        + (f" ... ({len(counts)} tags)" if len(counts) > n else "")
                    )
                elif cmd == "/goal":
                    print(format_goal({"goal": tools.goal, "path": tools.path}))
                    if tools.goal:
                        print(json.dumps({"goal": tools.goal, "path": tools.path}))
                else:
                    print(f"unknown command {cmd}; {HELP}")
                continue
            before = tools.goal
            if session is None:
                res = api.ask(
                    args.map_dir,
                    line,
                    no_llm=True,
                    tools=tools,
                    start=parse_start(args.start),
                    start_viewpoint=args.start_viewpoint,
                    transcript=False,
                )
                print(answer_text(res["answer"], res["mode"]))
                if not res["found"]:
                    print(format_goal(res))
            else:
                try:
                    turn = session.ask(line)
                except LLMUnavailable as exc:
                    print(f"tagmap chat: error: {exc}", file=sys.stderr)
                    continue
                print(turn.answer)
            if tools.goal is not None and tools.goal is not before:
                print(format_goal({"goal": tools.goal, "path": tools.path}))
            sys.stdout.flush()
    finally:
        if transcript is not None:
            transcript.close()
            print(f"transcript: {transcript.path}", file=sys.stderr)
        if rl is not None:
            readline, hist = rl
            with contextlib.suppress(OSError):
                readline.write_history_file(hist)
    return 0
