"""Test queries and their evaluation (``tagmap eval-queries``).

A queries file is UTF-8 text, one query per line, tab-separated; lines starting with ``#`` are
comments. The first other line may name the columns (``query``, ``acceptable``, ``category``,
``paper_success``, in any order); without such a header the columns are ``query<TAB>acceptable
[<TAB>paper_success]``. ``acceptable`` is one tag or several separated by ``|`` (the tags that
serve the request); ``-`` marks a request no tag serves. ``category`` groups requests in the
report (the project's: synonym, activity, need, room, unservable).

A request is servable on a map when one of its acceptable tags is a tag of the map with a region.
A servable request succeeds when the suggested entity (the tag of the goal that was set) is
acceptable, is a tag of the map, and a goal was set on one of its regions; an unservable one
succeeds when the answer is "not found" (``found: false``, no goal). The report gives the
success rate, the rate per category, and the precision and recall of "not found" (of the
answers that said "not found", the share that were unservable; of the unservable requests, the
share answered "not found").

Shipped sets: ``data/paper_queries.tsv`` (the paper's 25, with the paper's outcome),
``data/household_queries.tsv`` (25 written for the project before the first tag uses),
``data/assistant_queries_dev.tsv`` (65, issue 21's development set: the knowledge and the
"not found" rule were tuned on it) and ``data/assistant_queries_heldout.tsv`` (52, written before
any of that tuning and never tuned on).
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
DEV_QUERIES = DATA_DIR / "assistant_queries_dev.tsv"
HELDOUT_QUERIES = DATA_DIR / "assistant_queries_heldout.tsv"
HELDOUT2_QUERIES = DATA_DIR / "assistant_queries_heldout2.tsv"  # the untouched one (issue 21, second round)
COLUMNS = ("query", "acceptable", "category", "paper_success")
NOTHING = "-"  # the acceptable column of a request no tag serves


def read_queries(path: str | os.PathLike) -> list[dict]:
    """``[{"query", "acceptable": [tags], "category"?, "paper_success"?}]`` of a queries file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"{p}: queries file not found (lines of query<TAB>acceptable|tags; see data/paper_queries.tsv)"
        )
    out: list[dict] = []
    names = ["query", "acceptable", "paper_success"]
    for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cols = line.split("\t")
        if not out and cols[0].strip().lower() == "query":
            names = [c.strip().lower() for c in cols]
            unknown = [c for c in names if c not in COLUMNS]
            if unknown or "acceptable" not in names:
                raise InputError(f"{p}:{n}: header columns are {', '.join(COLUMNS)} (query and acceptable needed)")
            continue
        row = dict(zip(names, (c.strip() for c in cols)))
        if not row.get("query") or not row.get("acceptable"):
            raise InputError(f"{p}:{n}: expected query<TAB>acceptable tags (| between several), got {line[:60]!r}")
        q: dict[str, Any] = {
            "query": row["query"],
            "acceptable": [t.strip() for t in row["acceptable"].split("|") if t.strip() and t.strip() != NOTHING],
        }
        if row.get("category"):
            q["category"] = row["category"]
        if row.get("paper_success"):
            q["paper_success"] = row["paper_success"].lower() in ("yes", "true", "1", "y")
        out.append(q)
    if not out:
        raise InputError(f"{p}: no queries in the file")
    return out


def judge(result: dict, acceptable: list[str], map_tags: set[str], servable: bool | None = None) -> dict:
    """One answer against its acceptable tags (``servable``: whether one of them is a tag of the
    map with a region; None: assumed, as before unservable requests were counted)."""
    from tagmap.grounding.resolver import normalise

    goal = result.get("goal")
    entity = goal.get("tag") if goal else (result.get("suggested_tags") or [None])[0]
    ok_names = {normalise(t) for t in acceptable}
    is_ok = entity is not None and normalise(entity) in ok_names
    present = entity in map_tags
    found = result.get("found", goal is not None) and goal is not None
    out = {
        "entity": entity,
        "acceptable": is_ok,
        "in_map": present,
        "goal": goal.get("proposal_id") if goal else None,
        "found": bool(found),
        "servable": True if servable is None else bool(servable),
    }
    out["success"] = bool(is_ok and present and goal is not None) if out["servable"] else not found
    return out


def summarise(rows: list[dict]) -> dict:
    """Success per category and the precision and recall of "not found" over judged rows."""
    cats: dict[str, dict] = {}
    for r in rows:
        c = cats.setdefault(r.get("category") or "uncategorised", {"n_queries": 0, "n_success": 0})
        c["n_queries"] += 1
        c["n_success"] += int(r["success"])
    for c in cats.values():
        c["success_rate"] = round(c["n_success"] / c["n_queries"], 4)
    said = [r for r in rows if not r["found"]]
    unservable = [r for r in rows if not r["servable"]]
    right = sum(1 for r in said if not r["servable"])
    return {
        "categories": cats,
        "not_found": {
            "n_answered": len(said),
            "n_unservable": len(unservable),
            "n_correct": right,
            "precision": round(right / len(said), 4) if said else None,
            "recall": round(right / len(unservable), 4) if unservable else None,
        },
    }


def evaluate(
    map_dir: str | os.PathLike,
    queries: list[dict],
    method: str = "baseline",
    config=None,
    progress: bool = False,
    preset: str = "default",
    tools=None,
) -> dict:
    """Run ``method`` ('baseline', 'plain' or 'llm' with ``config``) on every query of a map
    (``tools``: an open ``TagMapTools`` of it to reuse)."""
    import tagmap.llm.api as api
    from tagmap.grounding.resolver import normalise

    tools = tools if tools is not None else api.open_tools(map_dir)
    tags = set(tools.tag_map.unique_tags())
    with_region = {normalise(t) for t in tags if tools.proposals_of(t)}
    rows = []
    it = queries
    if progress:
        from tqdm import tqdm

        it = tqdm(queries, desc=f"queries ({method})", unit="query", leave=False)
    for q in it:
        t0 = time.perf_counter()
        res = api.ask(map_dir, q["query"], method=method, config=config, tools=tools, transcript=False, preset=preset)
        servable = any(normalise(t) in with_region for t in q["acceptable"])
        row = {
            "query": q["query"],
            "category": q.get("category"),
            "acceptable_tags": q["acceptable"],
            **judge(res, q["acceptable"], tags, servable),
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
        **summarise(rows),
        "queries": rows,
    }
