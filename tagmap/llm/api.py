"""``tagmap.llm.ask(map_dir, query, ...)``: one request to a map, the dict ``tagmap ask --json``
prints (docs/llm.md):

``{"query", "answer", "found", "reason", "candidates", "suggested_tags", "goal", "path",
"tool_calls", "transcript", "map_dir", "run_hash", "mode"}`` with ``goal = {"tag", "proposal_id",
"box": [xmin, ymin, zmin, xmax, ymax, zmax], "votes", "point": [x, y, z], "viewpoint_id",
"yaw_rad", "method"} | None`` and ``path = {"length_m", "points", "method", "start",
"start_viewpoint_id"} | None``. ``found`` is false when the map has nothing for the request (then
``goal`` is null and ``reason`` says why; it is null when found); ``candidates`` are the map's
tags that serve the request best, ``[{"tag", "score"}]`` on the offline baseline's scale.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

log = logging.getLogger("tagmap")


def open_tools(map_dir: str | os.PathLike):
    from tagmap.tools import TagMapTools

    return TagMapTools.open(map_dir)


def run_hash(map_dir: str | os.PathLike) -> str | None:
    """The hash of the configuration that published the map: the manifest's ``run_hash`` when it
    has one, else ``build-status.json``'s (pipeline builds), else None (maps from other tools)."""
    d = Path(map_dir)
    for name in ("manifest.json", "build-status.json"):
        p = d / name
        if p.is_file():
            try:
                h = json.loads(p.read_text()).get("run_hash")
            except (OSError, ValueError, AttributeError):
                h = None
            if h:
                return str(h)
    return None


def no_server_note() -> str:
    from tagmap.llm.config import config_file

    return (
        "no LLM server configured (--base-url, TAGMAP_LLM_BASE_URL or OPENAI_BASE_URL, or [llm] base_url in "
        f"{config_file()}); running the offline baseline (--no-llm)"
    )


def pick_model(session) -> None:
    """No model configured: use the server's only model, else say which to choose from."""
    from tagmap.errors import InputError

    if session.config.model:
        return
    try:
        ids = [m.id for m in session.client.models.list()]
    except Exception as exc:  # noqa: BLE001 - any failure here means: the user must name one
        import openai

        if isinstance(exc, openai.APIConnectionError):
            raise session._error(exc) from None
        ids = []
    if len(ids) == 1:
        session.config.model = ids[0]
        return
    listed = f" (the server lists {', '.join(ids[:8])}{' ...' if len(ids) > 8 else ''})" if ids else ""
    raise InputError(f"no model configured: give --model, TAGMAP_LLM_MODEL or [llm] model{listed}")


def ask(
    map_dir: str | os.PathLike,
    query: str,
    *,
    no_llm: bool = False,
    method: str | None = None,
    base_url: str | None = None,
    model: str | None = None,
    api_key: str | None = None,
    config=None,
    start: Any = None,
    start_viewpoint: str | None = None,
    transcript: str | os.PathLike | bool | None = None,
    timeout_s: float | None = None,
    max_steps: int | None = None,
    max_retries: int | None = None,
    tools=None,
    preset: str = "default",
) -> dict:
    """One request to a map: an LLM with the map's tools when a server is configured (or given),
    else (or with ``no_llm``) the offline baseline. ``method`` forces 'llm', 'baseline' or 'plain'
    (plain MiniLM over tag names, the baseline's reference). ``transcript``: a path, False for
    none, None for the default (``MAP/transcripts/`` for LLM conversations, none for the
    baseline). ``tools``: an open ``TagMapTools`` of this map to reuse. ``preset``: the LLM's
    system prompt, ``default`` (it may answer that the map has nothing for the request) or
    ``paper`` (the paper's prompt as published)."""
    import tagmap.llm.config as llm_config
    from tagmap.errors import InputError

    if method not in (None, "llm", "baseline", "plain"):
        raise InputError(f"method {method!r}: use 'llm', 'baseline' or 'plain'")
    from tagmap.llm.prompt import PRESETS

    if preset not in PRESETS:
        raise InputError(f"--preset {preset!r}: use one of {', '.join(PRESETS)}")
    if no_llm:
        method = method if method in ("baseline", "plain") else "baseline"
    if method in (None, "llm"):
        config = config or llm_config.resolve(base_url, model, timeout_s, max_retries, max_steps, api_key)
        if config is None:
            if method == "llm":
                raise InputError("no LLM server configured: give --base-url (or TAGMAP_LLM_BASE_URL)")
            log.warning(no_server_note())
            method = "baseline"
        else:
            method = "llm"
    query = str(query)
    if not query.strip():
        raise InputError('the query is empty: say what the robot should do, e.g. "go to the fridge"')
    tools = tools if tools is not None else open_tools(map_dir)
    tools.set_start(start, start_viewpoint)
    tools.goal = tools.path = None
    tools.localized = []
    out: dict[str, Any] = {"query": query}
    path_written = None
    if method in ("baseline", "plain"):
        from tagmap.grounding import answers

        ranking = answers.plain_rank(tools.resolver, query) if method == "plain" else None
        res = answers.answer(tools, query, ranking=ranking)
        tr = _open_transcript(map_dir, transcript, "ask", None, default=False)
        if tr is not None:
            with tr:
                tr.write("session", map_dir=str(Path(map_dir)), run_hash=run_hash(map_dir), mode=method)
                tr.write("result", **{k: v for k, v in res.items()})
            path_written = str(tr.path)
        out.update(
            answer=res["answer"],
            found=res["found"],
            reason=res["reason"],
            candidates=res["candidates"],
            suggested_tags=res["suggested_tags"],
            goal=res["goal"],
            path=res["path"],
            tool_calls=res["tool_calls"],
        )
    else:
        from tagmap.llm.client import ChatSession
        from tagmap.llm.prompt import system_prompt

        tr = _open_transcript(map_dir, transcript, "ask", config, default=True)
        try:
            if tr is not None:
                tr.write(
                    "session",
                    map_dir=str(Path(map_dir)),
                    run_hash=run_hash(map_dir),
                    mode="llm",
                    server=config.public(),
                )
            session = ChatSession(tools, config, system_prompt(tools.resolver.tags, preset=preset), tr)
            pick_model(session)
            turn = session.ask(query)
            out.update(
                answer=turn.answer,
                **llm_verdict(tools, query, tools.goal),
                suggested_tags=list(tools.localized),
                goal=tools.goal,
                path=tools.path,
                tool_calls=turn.tool_calls,
            )
            if turn.stopped:
                out["stopped"] = turn.stopped
            if tr is not None:
                tr.write("result", **{k: v for k, v in out.items()})
        finally:
            if tr is not None:
                tr.close()
                path_written = str(tr.path)
    out.update(transcript=path_written, map_dir=str(Path(map_dir).resolve()), run_hash=run_hash(map_dir), mode=method)
    return out


def llm_verdict(tools, query: str, goal: dict | None) -> dict:
    """``found``, ``reason`` and ``candidates`` of an LLM answer: found when the model set a goal;
    the candidates are the baseline's, on its scale, so both modes answer alike."""
    from tagmap.grounding.answers import baseline_for, candidates

    ranking = baseline_for(tools).rank(query) if tools.resolver.tags else []
    return {
        "found": goal is not None,
        "reason": None if goal is not None else "the model set no navigation goal (see its answer)",
        "candidates": candidates(ranking),
    }


def _open_transcript(map_dir, transcript, kind: str, config, default: bool):
    from tagmap.llm.transcript import Transcript, default_path

    if transcript is False or (transcript is None and not default):
        return None
    path = default_path(map_dir, kind) if transcript in (None, True) else Path(transcript)
    secrets = [config.api_key] if config is not None else []
    try:
        return Transcript(path, secrets)
    except OSError as exc:
        from tagmap.errors import InputError

        raise InputError(f"--transcript {path}: cannot write it ({exc.strerror}); give a writable path") from None
