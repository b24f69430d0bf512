"""`tagmap eval-queries MAP --queries FILE`: how well requests are grounded on a map. Per query:
the suggested entity (the tag of the goal set), whether it is acceptable and present in the map,
the goal, and in the end the success rate, the rate per category and the precision and recall of
"not found". A request whose acceptable tags are all missing from the map is unservable there:
it succeeds when answered "not found". With `--no-llm` (or no server configured) the offline
baseline runs, and plain MiniLM similarity over the tag names is measured in the same run for
reference; with a server (`--base-url` ...) the LLM answers each query in a fresh conversation.
FILE: lines of query<TAB>acceptable tags (| between several) with an optional header naming the
columns query, acceptable, category, paper_success; the project ships the paper's 25
(data/paper_queries.tsv), 25 household requests (data/household_queries.tsv), and issue 21's
development and held-out sets (data/assistant_queries_dev.tsv, data/assistant_queries_heldout.tsv).
`tagmap eval-queries --synthetic DIR` first writes the seeded synthetic map those figures are
measured on (docs/llm.md) to DIR and evaluates it; `--vocabulary apartment|household_ram|FILE`
makes it the map of one evaluation vocabulary instead.

examples:
  tagmap eval-queries demo_out/map --queries data/paper_queries.tsv --no-llm
  tagmap eval-queries --synthetic /tmp/qmap --queries data/paper_queries.tsv --json
  tagmap eval-queries --synthetic /tmp/ram --vocabulary household_ram --queries data/assistant_queries_heldout.tsv
  tagmap eval-queries MAP --queries data/paper_queries.tsv --base-url http://127.0.0.1:8080/v1
"""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command
    from tagmap.cli.ask import add_llm_arguments

    p = add_command(
        subparsers,
        "eval-queries",
        help="success rate of grounding test queries on a map",
        description=__doc__.split("\n\nexamples:")[0],
        epilog="examples:" + __doc__.split("examples:")[1],
    )
    p.add_argument("map_dir", metavar="MAP", nargs="?", help="map directory")
    p.add_argument("--queries", metavar="FILE", help="queries file (default: the paper's 25, data/paper_queries.tsv)")
    p.add_argument("--synthetic", metavar="DIR", help="write the seeded synthetic query map to DIR and use it")
    p.add_argument("--seed", type=int, default=0, help="seed of --synthetic (default 0)")
    p.add_argument(
        "--vocabulary",
        metavar="NAME|FILE",
        help="with --synthetic: the map of this evaluation vocabulary (apartment, household_ram, or a "
        "tag<TAB>kind file) instead of the paper's entities",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object with every row")
    add_llm_arguments(p)
    p.set_defaults(func=run)


def _table(result: dict) -> str:
    lines = [f"{'query':<58} {'entity':<16} {'ok':>2} {'map':>3} {'goal':<18} success"]
    for r in result["queries"]:
        goal = str(r["goal"]) if r["found"] else ("not found" if r["servable"] else "not found (right)")
        lines.append(
            f"{r['query'][:58]:<58} {str(r['entity'])[:16]:<16} {'y' if r['acceptable'] else 'n':>2} "
            f"{'y' if r['in_map'] else 'n':>3} {goal[:18]:<18} {'yes' if r['success'] else 'NO'}"
        )
    return "\n".join(lines)


def _summary(name: str, r: dict) -> list[str]:
    cats = ", ".join(f"{c} {v['n_success']}/{v['n_queries']}" for c, v in sorted(r["categories"].items()))
    nf = r["not_found"]
    pr = "n/a" if nf["precision"] is None else f"{100 * nf['precision']:.0f} %"
    rc = "n/a" if nf["recall"] is None else f"{100 * nf['recall']:.0f} %"
    return [
        f"{name}: {r['n_success']}/{r['n_queries']} = {100 * r['success_rate']:.0f} % successful",
        f"  per category: {cats}",
        f"  'not found': said {nf['n_answered']} times, {nf['n_correct']} right; {nf['n_unservable']} requests "
        f"unservable on this map; precision {pr}, recall {rc}",
    ]


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.llm import api
    from tagmap.llm.client import LLMUnavailable
    from tagmap.llm.queries import PAPER_QUERIES, evaluate, read_queries

    if bool(args.map_dir) == bool(args.synthetic):
        raise InputError("give a MAP directory or --synthetic DIR (one of them)")
    if args.vocabulary and not args.synthetic:
        raise InputError("--vocabulary builds a synthetic map: give it with --synthetic DIR")
    if args.synthetic:
        from tagmap.llm.synthetic import build_query_map

        map_dir = str(build_query_map(args.synthetic, seed=args.seed, vocabulary=args.vocabulary))
        print(f"wrote the synthetic query map {map_dir} (seed {args.seed})", file=sys.stderr)
    else:
        map_dir = args.map_dir
    queries = read_queries(args.queries or PAPER_QUERIES)
    from tagmap.cli.ask import llm_config

    config = None if args.no_llm else llm_config(args)
    if config is None and not args.no_llm:
        print(f"tagmap: {api.no_server_note()}", file=sys.stderr)
    progress = sys.stderr.isatty()
    try:
        if config is None:
            results = [
                evaluate(map_dir, queries, "baseline", progress=progress),
                evaluate(map_dir, queries, "plain", progress=progress),
            ]
        else:
            results = [evaluate(map_dir, queries, "llm", config=config, progress=progress, preset=args.preset)]
    except LLMUnavailable as exc:
        print(f"tagmap eval-queries: error: {exc}", file=sys.stderr)
        return 3
    out = {
        "map_dir": map_dir,
        "queries_file": str(args.queries or PAPER_QUERIES),
        "run_hash": api.run_hash(map_dir),
        "results": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    names = {"baseline": "offline baseline", "plain": "plain MiniLM on tag names (reference)", "llm": "LLM"}
    print(_table(results[0]))
    print()
    for r in results:
        print("\n".join(_summary(names[r["method"]], r)))
    return 0
