"""Benchmark: LLM grounding without an LLM (issue 8), medians of repeated runs.

1. Latency on the seeded 100-tag synthetic map (``tagmap.llm.synthetic``, 9 rooms): a fresh
   ``tagmap ask MAP QUERY --no-llm`` process, model load included (target < 3 s), with the
   embedding cache cold (first run) and warm; the same through the Python API in a fresh process
   (``python -c "tagmap.llm.ask(...)"``) and ``tagmap --help`` alone (what importing every CLI
   subcommand costs: anything there is not grounding); a warm query in a process that has the map
   open (target < 100 ms).
2. Loading all-MiniLM-L6-v2: the numpy encoder (``tagmap.llm.embedding``) vs sentence-transformers
   (fresh processes), and embedding RAM's 4585 tags (a RAM map's cold cache).
3. Success rates on the paper's 25 queries and the 25 held-out household requests, on the seed-0
   synthetic map (the 25 entities + the procedural apartment + generic tags): the offline
   baseline and plain MiniLM over tag names, measured in the same run.

    .venv/bin/python benchmarks/bench_llm.py [--quick] [--repeat N]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

QUERIES = [
    "please heat up my lunch",
    "go to the fridge",
    "somewhere to sleep",
    "get me something to read",
    "take out the trash",
]


def _env() -> dict:
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "HF_HUB_OFFLINE": "1",
        **{k: "" for k in ("TAGMAP_LLM_BASE_URL", "OPENAI_BASE_URL")},
    }


def _fresh(args: list[str]) -> float:
    """Wall seconds of a fresh process (its CPU seconds, user + system, are appended to _LAST_CPU)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=_env())
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_llm: {' '.join(args[:3])} failed: {p.stderr.strip()[-300:]}")
    _LAST_CPU.append((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
    return dt


_LAST_CPU: list[float] = []


def _runs(n: int, make) -> tuple[float, float]:
    """(median wall, median CPU) seconds of n fresh processes ``make(i)``."""
    walls, cpus = [], []
    for i in range(n):
        walls.append(_fresh(make(i)))
        cpus.append(_LAST_CPU[-1])
    return statistics.median(walls), statistics.median(cpus)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_llm.py", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no RAM-vocabulary embedding")
    ap.add_argument("--repeat", type=int, default=None, help="runs per figure (default 5, --quick 3)")
    args = ap.parse_args(argv)
    n = args.repeat or (3 if args.quick else 5)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from tagmap.llm.synthetic import build_query_map

    cli = ["-c", "import sys; from tagmap.cli import main; sys.exit(main())"]
    with tempfile.TemporaryDirectory() as tmp:
        m100 = build_query_map(Path(tmp) / "map100", seed=1, n_tags=100)
        from tagmap import artifacts

        n_tags = len(artifacts.load_map(m100))
        cold = _runs(1, lambda i: [*cli, "ask", str(m100), QUERIES[0], "--no-llm"])
        warm = _runs(n, lambda i: [*cli, "ask", str(m100), QUERIES[i % len(QUERIES)], "--no-llm"])
        api = _runs(
            n,
            lambda i: [
                "-c",
                f"from tagmap.llm import ask; ask({str(m100)!r}, {QUERIES[i % len(QUERIES)]!r}, no_llm=True)",
            ],
        )
        helps = _runs(n, lambda i: [*cli, "--help"])
        from tagmap.llm import api as llm_api

        tools = llm_api.open_tools(m100)
        llm_api.ask(m100, QUERIES[0], no_llm=True, tools=tools)  # the map and model are loaded
        times = []
        for i in range(max(n, 5) * 2):
            t0 = time.perf_counter()
            llm_api.ask(m100, QUERIES[i % len(QUERIES)], no_llm=True, tools=tools)
            times.append(time.perf_counter() - t0)
        print(f"latency, {n_tags}-tag synthetic map, medians of {n} fresh processes (target < 3 s), wall / CPU:")
        print(
            f"  tagmap ask --no-llm, fresh process, embedding cache cold : {cold[0]:6.2f} s / {cold[1]:5.2f} s (one "
            "run)"
        )
        print(f"  tagmap ask --no-llm, fresh process, cache warm           : {warm[0]:6.2f} s / {warm[1]:5.2f} s")
        print(f"  tagmap.llm.ask(no_llm=True), fresh python process        : {api[0]:6.2f} s / {api[1]:5.2f} s")
        print(f"  tagmap --help (imports of every CLI subcommand)          : {helps[0]:6.2f} s / {helps[1]:5.2f} s")
        print(
            f"  warm query, map open (target < 100 ms)                   : {1000 * statistics.median(times):6.1f} ms "
            f"(median of {len(times)})"
        )

        load = _runs(n, lambda i: ["-c", "from tagmap.llm.embedding import MiniLM; MiniLM().encode(['fridge'])"])
        st = _runs(
            max(1, n // 2),
            lambda i: [
                "-c",
                "from sentence_transformers import SentenceTransformer as S; "
                "from tagmap.llm.embedding import default_model_dir as d; "
                "S(str(d()), device='cpu').encode(['fridge'])",
            ],
        )
        print("\nall-MiniLM-L6-v2, fresh process: import, load, one embedding (wall / CPU):")
        print(f"  numpy + tokenizers + safetensors (tagmap.llm.embedding)  : {load[0]:6.2f} s / {load[1]:5.2f} s")
        print(f"  sentence-transformers                                    : {st[0]:6.2f} s / {st[1]:5.2f} s")
        if not args.quick:
            from tagmap.llm.embedding import MiniLM

            shared = Path(os.environ.get("TAGMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
            tags = shared / "ram-vocabulary" / "ram_tag_list.txt"
            if tags.is_file():
                names = tags.read_text().splitlines()
                model = MiniLM()
                t0 = time.perf_counter()
                model.encode(names)
                print(
                    f"  embedding RAM's {len(names)} tags (cold cache of a RAM map) : {time.perf_counter() - t0:6.2f} s"
                )

        from tagmap.llm.queries import HOUSEHOLD_QUERIES, PAPER_QUERIES, evaluate, read_queries

        m0 = build_query_map(Path(tmp) / "map0", seed=0)
        print(f"\nsuccess rates, seed-0 synthetic map ({len(artifacts.load_map(m0))} tags), same run:")
        for name, f in (("paper's 25 queries", PAPER_QUERIES), ("25 held-out household requests", HOUSEHOLD_QUERIES)):
            qs = read_queries(f)
            b = evaluate(m0, qs, "baseline")
            p = evaluate(m0, qs, "plain")
            print(
                f"  {name:<31}: offline baseline {b['n_success']:>2}/{b['n_queries']} "
                f"({100 * b['success_rate']:.0f} %), plain MiniLM on tag names {p['n_success']:>2}/{p['n_queries']} "
                f"({100 * p['success_rate']:.0f} %)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
