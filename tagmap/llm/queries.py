"""Test queries and their evaluation (``tagmap eval-queries``).

A queries file is UTF-8 text, one query per line: ``query<TAB>acceptable[<TAB>...]`` where
``acceptable`` is one tag or several separated by ``|``; lines starting with ``#`` are comments.
``data/paper_queries.tsv`` holds the paper's 25 (third column: the paper's outcome);
``data/household_queries.tsv`` 25 more, written for this project and kept out of tuning.

A query succeeds when the suggested entity (the tag of the goal that was set; without a goal,
the first tag suggested) is acceptable, is a tag of the map, and a goal was set on one of its
regions.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.resources import data_dir

DATA_DIR = data_dir()
PAPER_QUERIES = DATA_DIR / "paper_queries.tsv"
HOUSEHOLD_QUERIES = DATA_DIR / "household_queries.tsv"


def read_queries(path: str | os.PathLike) -> list[dict]:
    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"{p}: queries file not found (lines of query<TAB>acceptable|tags; see data/paper_queries.tsv)"
        )
    out = []
    for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cols = line.split("\t")
        if len(cols) < 2 or not cols[0].strip() or not cols[1].strip():
            raise InputError(f"{p}:{n}: expected query<TAB>acceptable tags (| between several), got {line[:60]!r}")
        q: dict[str, Any] = {
            "query": cols[0].strip(),
            "acceptable": [t.strip() for t in cols[1].split("|") if t.strip()],
        }
        if len(cols) > 2 and cols[2].strip():
            q["paper_success"] = cols[2].strip().lower() in ("yes", "true", "1", "y")
        out.append(q)
    if not out:
        raise InputError(f"{p}: no queries in the file")
    return out


def judge(result: dict, acceptable: list[str], map_tags: set[str]) -> dict:
    from tagmap.llm.resolver import normalise

    goal = result.get("goal")
    entity = goal.get("tag") if goal else (result.get("suggested_tags") or [None])[0]
    ok_names = {normalise(t) for t in acceptable}
    is_ok = entity is not None and normalise(entity) in ok_names
    present = entity in map_tags
    return {
        "entity": entity,
        "acceptable": is_ok,
        "in_map": present,
        "goal": goal.get("proposal_id") if goal else None,
        "success": bool(is_ok and present and goal is not None),
    }


def evaluate(
    map_dir: str | os.PathLike, queries: list[dict], method: str = "baseline", config=None, progress: bool = False
) -> dict:
    """Run ``method`` ('baseline', 'plain' or 'llm' with ``config``) on every query of a map."""
    from tagmap.llm import api

    tools = api.open_tools(map_dir)
    tags = set(tools.tag_map.unique_tags())
    rows = []
    it = queries
    if progress:
        from tqdm import tqdm

        it = tqdm(queries, desc=f"queries ({method})", unit="query", leave=False)
    for q in it:
        t0 = time.perf_counter()
        res = api.ask(map_dir, q["query"], method=method, config=config, tools=tools, transcript=False)
        row = {
            "query": q["query"],
            "acceptable_tags": q["acceptable"],
            **judge(res, q["acceptable"], tags),
            "suggested_tags": res["suggested_tags"],
            "tool_calls": res["tool_calls"],
            "seconds": round(time.perf_counter() - t0, 3),
        }
        if "paper_success" in q:
            row["paper_success"] = q["paper_success"]
        rows.append(row)
        tools.goal = tools.path = None
    n_ok = sum(r["success"] for r in rows)
    return {
        "method": method,
        "n_queries": len(rows),
        "n_success": n_ok,
        "success_rate": round(n_ok / len(rows), 4) if rows else None,
        "queries": rows,
    }
