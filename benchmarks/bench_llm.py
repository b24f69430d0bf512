"""Benchmark: the offline assistant (issues 8 and 21), medians of repeated runs, machine load shown.

1. The one-second path: a fresh ``tagmap ask MAP QUERY --no-llm --json`` on a built map with a
   mesh and a pose graph (the procedural 7-room apartment, labels tagger, built here with
   ``tagmap.driver.build_map``): the first request on the fresh map (the shipped embeddings
   leave it nothing to embed, the mesh is read and checked once), then the median of fresh processes (target
   1.0 s on a quiet 2-core machine), wall and CPU; inside one fresh process the split into
   imports, opening the map and the request (encoding, ranking, goal), and the heavy packages it
   imported (none of open3d, torch, plotly, scipy, pandas); warm requests in one process
   (target 50 ms).
2. Grounding: the paper's 25 and the household requests on the seed-0 synthetic map (the paper's
   entities), the project's development and held-out sets on the two evaluation vocabularies
   (``--vocabulary apartment`` and ``household_ram`` synthetic maps) and on the built apartment:
   success, per category, the precision and recall of "not found"; plain MiniLM on tag names in
   the same run; the paper's 25 with and without the hand-written overlay.
3. (not ``--quick``) Loading MiniLM in numpy vs sentence-transformers, and embedding RAM's tags.

    .venv/bin/python benchmarks/bench_llm.py [--quick] [--repeat N]

Timings move with the machine's load (printed first); the integrator retakes them on a quiet one.
"""

from __future__ import annotations

import argparse
import json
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
# as `tagmap ask` does (tagmap/cli/ask.py, one_blas_thread): a request is one short sentence, and
# BLAS threads only wait on each other; the in-process figures run under the same setting
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

QUERIES = [
    "please heat up my lunch",
    "go to the fridge",
    "somewhere to sleep",
    "get me something to read",
    "wash my hands",
]
HEAVY = ("open3d", "torch", "plotly", "dash", "scipy", "pandas", "transformers", "sentence_transformers")
SPLIT = """
import json, sys, time
t0 = time.perf_counter()
from tagmap.llm import api
from tagmap.tools import TagMapTools
t1 = time.perf_counter()
tools = TagMapTools.open(sys.argv[1])
t2 = time.perf_counter()
res = api.ask(sys.argv[1], sys.argv[2], no_llm=True, tools=tools)
t3 = time.perf_counter()
heavy = [m for m in json.loads(sys.argv[3]) if m in sys.modules]
print(json.dumps({"imports": t1 - t0, "open": t2 - t1, "request": t3 - t2, "heavy": heavy, "goal": res["goal"]["tag"]}))
"""


def _env() -> dict:
    return {
        **{k: v for k, v in os.environ.items() if not k.startswith(("TAGMAP_LLM_", "OPENAI_"))},
        "HF_HUB_OFFLINE": "1",
    }


_LAST_CPU: list[float] = []


def _fresh(args: list[str]) -> tuple[float, str]:
    """(wall seconds, stdout) of a fresh process; its CPU seconds go to _LAST_CPU."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=_env())
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_llm: {' '.join(args[:3])} failed: {p.stderr.strip()[-400:]}")
    _LAST_CPU.append((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
    return dt, p.stdout


def _runs(n: int, make) -> tuple[float, float]:
    """(median wall, median CPU) seconds of n fresh processes ``make(i)``."""
    walls, cpus = [], []
    for i in range(n):
        walls.append(_fresh(make(i))[0])
        cpus.append(_LAST_CPU[-1])
    return statistics.median(walls), statistics.median(cpus)


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load averages {one:.2f} / {five:.2f} / {fifteen:.2f} on {os.cpu_count()} cores"


def _built_apartment(root: Path, quick: bool) -> Path:
    from tagmap.driver import build_map
    from tagmap.scenes.procedural import generate_scene
    from tagmap.stages.options import BuildOptions

    rooms, frames = (7, 80)
    scene = generate_scene(
        root / "scene", seed=0, n_rooms=rooms, n_frames=frames, width=160, height=120, progress=False
    )
    return build_map(scene, root / "map", BuildOptions.from_flat(tagger_threads=1))


def _quality(name: str, map_dir: Path, queries_file: Path, plain: bool = True, tools=None) -> None:
    from tagmap.llm.queries import evaluate, read_queries

    qs = read_queries(queries_file)
    b = evaluate(map_dir, qs, "baseline", tools=tools)
    line = f"  {name:<46}: {b['n_success']:>2}/{b['n_queries']} ({100 * b['success_rate']:.0f} %)"
    if plain:
        p = evaluate(map_dir, qs, "plain")
        line += f"   plain MiniLM {p['n_success']:>2}/{p['n_queries']}"
    nf = b["not_found"]
    cats = ", ".join(f"{c} {v['n_success']}/{v['n_queries']}" for c, v in sorted(b["categories"].items()))
    servable = [r for r in b["queries"] if r["servable"]]
    false_nf = sum(not r["found"] for r in servable)
    print(line)
    print(
        f"      servable {sum(r['success'] for r in servable)}/{len(servable)}, false 'not found' {false_nf}; "
        f"'not found' precision {nf['precision']}, recall {nf['recall']} "
        f"({nf['n_correct']}/{nf['n_unservable']}); {cats}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_llm.py", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats, fewer query sets, no model-loading figures")
    ap.add_argument("--repeat", type=int, default=None, help="fresh processes per figure (default 5, --quick 3)")
    ap.add_argument("--latency-only", action="store_true", help="only the timings (no grounding figures)")
    args = ap.parse_args(argv)
    n = args.repeat or (3 if args.quick else 5)
    print(f"machine: {_load()}")
    # the package's bytecode, once: an environment with PYTHONDONTWRITEBYTECODE would otherwise
    # compile every tagmap module in every fresh process (about 0.2 s that installs do not pay)
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(REPO / "tagmap")], check=False, env=_env())
    from tagmap.llm.queries import DEV_QUERIES, HELDOUT2_QUERIES, HELDOUT_QUERIES, HOUSEHOLD_QUERIES, PAPER_QUERIES
    from tagmap.llm.synthetic import build_query_map

    cli = ["-c", "import sys; from tagmap.cli import main; sys.exit(main())"]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        built = _built_apartment(Path(tmp) / "apartment", args.quick)
        from tagmap.mapdir import artifacts

        n_tags = len(artifacts.load_map(built))
        mesh_mb = (built / "mesh.ply").stat().st_size / 1e6
        print(
            f"\nbuilt map: the procedural 7-room apartment (labels tagger), {n_tags} tags, mesh.ply {mesh_mb:.0f} MB, "
            f"pose graph; built in {time.perf_counter() - t0:.0f} s"
        )
        ask = lambda i: [*cli, "ask", str(built), QUERIES[i % len(QUERIES)], "--no-llm", "--json"]  # noqa: E731
        warm_up = _runs(1, ask)
        cold = _runs(n, ask)
        _fresh(["-c", SPLIT, str(built), QUERIES[0], json.dumps(HEAVY)])
        split = json.loads(_fresh(["-c", SPLIT, str(built), QUERIES[0], json.dumps(HEAVY)])[1])
        from tagmap.llm import api as llm_api

        tools = llm_api.open_tools(built)
        llm_api.ask(built, QUERIES[0], no_llm=True, tools=tools)
        times, cpu = [], []
        for i in range(max(n, 5) * 4):
            t, c = time.perf_counter(), time.process_time()
            llm_api.ask(built, QUERIES[i % len(QUERIES)], no_llm=True, tools=tools)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        print(f"`tagmap ask MAP QUERY --no-llm --json`, {_load()}:")
        print(f"  first request on the fresh map            : {warm_up[0]:6.2f} s wall / {warm_up[1]:5.2f} s CPU")
        print(f"  fresh process, median of {n} (target 1.0 s) : {cold[0]:6.2f} s wall / {cold[1]:5.2f} s CPU")
        print(
            f"  inside one fresh process                  : imports {split['imports']:.2f} s, open the map "
            f"{split['open']:.2f} s, the request (encode, rank, goal) {split['request']:.2f} s"
        )
        heavy = ", ".join(split["heavy"]) or "none"
        print(f"  heavy packages imported                   : {heavy} (of {', '.join(HEAVY)})")
        print(
            f"  warm request, map open (target 50 ms)     : {1000 * statistics.median(times):6.1f} ms wall / "
            f"{1000 * statistics.median(cpu):.1f} ms CPU (median of {len(times)})"
        )
        helps = _runs(n, lambda i: [*cli, "--help"])
        print(f"  tagmap --help                             : {helps[0]:6.2f} s wall / {helps[1]:5.2f} s CPU")

        if args.latency_only:
            return 0
        print(f"\ngrounding, offline baseline ({_load()}):")
        s0 = build_query_map(Path(tmp) / "s0", seed=0)
        a = build_query_map(Path(tmp) / "vocab_apartment", seed=0, vocabulary="apartment")
        b = build_query_map(Path(tmp) / "vocab_ram", seed=0, vocabulary="household_ram")
        _quality("paper's 25, seed-0 synthetic map", s0, PAPER_QUERIES)
        from tagmap.grounding.baseline import Baseline
        from tagmap.tools import TagMapTools

        no_overlay = TagMapTools.open(s0)
        counts = no_overlay.tag_map.tag_counts()
        no_overlay._baseline = Baseline(
            no_overlay.resolver, counts, int(no_overlay.tag_map.viewpoints.kept.sum()), uses={}
        )
        _quality("paper's 25, same map, without the overlay", s0, PAPER_QUERIES, plain=False, tools=no_overlay)
        _quality("household requests, seed-0 synthetic map", s0, HOUSEHOLD_QUERIES)
        sets = [("held-out 2 (untouched)", HELDOUT2_QUERIES)]
        sets += [] if args.quick else [("held-out 1 (development now)", HELDOUT_QUERIES), ("development", DEV_QUERIES)]
        for set_name, f in sets:
            _quality(f"{set_name} set, apartment vocabulary (34 tags)", a, f)
            _quality(f"{set_name} set, RAM-spelled vocabulary (136 tags)", b, f)
            _quality(f"{set_name} set, the built apartment", built, f)

        if not args.quick:
            load = _runs(
                n, lambda i: ["-c", "from tagmap.grounding.embedding import MiniLM; MiniLM().encode(['fridge'])"]
            )
            st = _runs(
                max(1, n // 2),
                lambda i: [
                    "-c",
                    "from sentence_transformers import SentenceTransformer as S; "
                    "from tagmap.grounding.embedding import default_model_dir as d; "
                    "S(str(d()), device='cpu').encode(['fridge'])",
                ],
            )
            print(f"\nall-MiniLM-L6-v2, fresh process: import, load, one embedding ({_load()}):")
            print(f"  numpy + tokenizers (tagmap.grounding.embedding) : {load[0]:6.2f} s wall / {load[1]:5.2f} s CPU")
            print(f"  sentence-transformers                     : {st[0]:6.2f} s wall / {st[1]:5.2f} s CPU")
            from tagmap.grounding.embedding import MiniLM

            names = (REPO / "data" / "ram" / "ram_tag_list.txt").read_text().splitlines()
            model = MiniLM()
            t = time.perf_counter()
            model.encode(names)
            print(f"  embedding RAM's {len(names)} tags with the model              : {time.perf_counter() - t:6.2f} s")
            t = time.perf_counter()
            model.encode_known(names)
            print(
                f"  the same from the shipped embeddings (a RAM map's first request): {time.perf_counter() - t:6.2f} s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
