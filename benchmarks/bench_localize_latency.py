"""Benchmark: one tag on a loaded 10,000-view map, no precomputed proposals (issue 12).

The map (``bench_authors_voting.synthetic_map``): 10,000 viewpoints over 9 x 9 m (640x480, f = 525,
far 3 m), 1,000 point tags (about 315 viewpoints each) and 3 generic tags seen by 5,000 random
viewpoints each (RAM's "floor", "wall"). "Loaded" = after ``TagMapTools.open``
(docs/localization.md, "The grid engine"), which here also builds the frustum index; load and
query times are reported separately.

Printed: load time (map files, frustum index), index memory and process RSS; per-query latency of
``localize_tag`` with the shared index (p50/p90/p99/max over the point tags; median over runs for each
generic tag) with issue 13's defaults and with ``--preset paper``, with confidence weighting on,
through ``TagMapTools.localize_tag`` (the tool's dict), with ``score="ratio"``, and the reference
engine (``tests/localization_reference.py``) on a sample (both option sets); targets: median
<= 50 ms, a 5,000-view tag <= 250 ms.

    .venv/bin/python benchmarks/bench_localize_latency.py [--quick] [--runs 3]
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_authors_voting import synthetic_map  # noqa: E402

from tagmap.localization.options import LocalizationOptions as LocalizationParams  # noqa: E402
from tagmap.localization.proposals import build_index, localize_tag  # noqa: E402
from tagmap.mapdir import artifacts  # noqa: E402
from tagmap.tools import TagMapTools  # noqa: E402
from tests.localization_reference import ReferenceEngine  # noqa: E402  (the oracle, in the tests)


def rss_mb(field: str = "VmRSS") -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def latencies(fn, tags: list[str]) -> np.ndarray:
    out = []
    for t in tags:
        t0 = time.perf_counter()
        fn(t)
        out.append(time.perf_counter() - t0)
    return np.array(out) * 1000


def fmt(ms: np.ndarray) -> str:
    return (
        f"p50 {np.percentile(ms, 50):7.1f}  p90 {np.percentile(ms, 90):7.1f}  p99 {np.percentile(ms, 99):7.1f}  "
        f"max {ms.max():7.1f} ms"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="200 point tags, reference on 5 tags")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--views", type=int, default=10_000)
    args = ap.parse_args(argv)
    params = LocalizationParams()
    tm0 = synthetic_map(args.views, 1000, generic=3, generic_views=args.views // 2)
    point_tags = [t for t in tm0.unique_tags() if t.startswith("tag")]
    generic = [t for t in tm0.unique_tags() if t.startswith("generic")]
    if args.quick:
        point_tags = point_tags[:200]
    views_per_tag = np.median([len(tm0.observations(t).rows) for t in point_tags])
    print(
        f"# {args.views} views, {len(point_tags)} point tags (median {views_per_tag:.0f} views), "
        f"{len(generic)} generic tags ({len(tm0.observations(generic[0]).rows)} views); runs {args.runs}, medians",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as d:
        artifacts.save_map(d, tm0)
        del tm0
        gc.collect()
        rss0 = rss_mb()
        loads, index_s, tools = [], [], None
        for _ in range(args.runs):
            tools = None
            gc.collect()
            t0 = time.perf_counter()
            tools = TagMapTools.open(d, precompute=False)
            t1 = time.perf_counter()
            index = tools.frustum_index
            t2 = time.perf_counter()
            loads.append(t1 - t0)
            index_s.append(t2 - t1)
        rss1 = rss_mb()
    tm = tools.tag_map
    print(
        f"load: map files {np.median(loads):.2f} s + frustum index {np.median(index_s):.2f} s = "
        f"{np.median(loads) + np.median(index_s):.2f} s; index {index.nbytes() / 2**20:.1f} MiB "
        f"({index.lin.size:,} voxel ids), RSS {rss0:.0f} -> {rss1:.0f} MiB"
    )
    rows = []

    def run(name: str, fn, tags_point, tags_generic) -> None:
        pt = np.median([latencies(fn, tags_point) for _ in range(args.runs)], axis=0)
        gen = [float(np.median(latencies(fn, [g] * args.runs))) for g in tags_generic]
        rows.append((name, pt, gen))
        print(f"{name:<44} point tags: {fmt(pt)};  generic: " + ", ".join(f"{g:.0f}" for g in gen) + " ms", flush=True)

    paper = LocalizationParams.preset("paper")
    run("defaults: localize_tag, shared index", lambda t: localize_tag(tm, t, params, index=index), point_tags, generic)
    run("paper: localize_tag, shared index", lambda t: localize_tag(tm, t, paper, index=index), point_tags, generic)
    weighted = LocalizationParams(weight_by_confidence=True)
    run(
        "defaults: localize_tag, shared index, weighted",
        lambda t: localize_tag(tm, t, weighted, index=index),
        point_tags,
        generic,
    )

    def tool_call(t: str) -> None:
        tools._by_tag.pop(t, None)  # a first call for the tag: no cached proposals
        tools.localize_tag(t)

    run("defaults: TagMapTools.localize_tag (first call)", tool_call, point_tags, generic)
    ratio = LocalizationParams(score="ratio")  # its index holds every kept view (what TagMapTools builds for it)
    t0 = time.perf_counter()
    ratio_index = build_index(tm, ratio)
    print(f"ratio: index of every kept view {time.perf_counter() - t0:.2f} s", flush=True)
    run("ratio: localize_tag, its index", lambda t: localize_tag(tm, t, ratio, index=ratio_index), point_tags, generic)
    peak = rss_mb("VmHWM")
    sample = point_tags[:: max(1, len(point_tags) // (5 if args.quick else 30))]
    for k, (name, p) in enumerate((("defaults", params), ("paper", paper))):
        ref_pt = latencies(lambda t, p=p: localize_tag(tm, t, p, engine=ReferenceEngine()), sample)
        ref_gen = latencies(lambda t, p=p: localize_tag(tm, t, p, engine=ReferenceEngine()), generic[:1])
        fast_pt = rows[k][1][:: max(1, len(point_tags) // (5 if args.quick else 30))]
        print(
            f"{name + ': reference, no index':<44} point tags ({len(sample)} sampled): p50 {np.median(ref_pt):.1f} ms "
            f"(fast on the same tags {np.median(fast_pt):.1f} ms); generic: {ref_gen[0]:.0f} ms  ->  speed-up "
            f"{np.median(ref_pt) / np.median(fast_pt):.0f}x (p50), {ref_gen[0] / rows[k][2][0]:.0f}x (generic)"
        )
    print(f"# peak RSS {peak:.0f} MiB")
    med = max(float(np.median(rows[k][1])) for k in (0, 1))
    gen = max(max(rows[k][2]) for k in (0, 1))
    print(
        f"# targets (worst of defaults and paper): median <= 50 ms {'met' if med <= 50 else 'MISSED'} "
        f"({med:.1f} ms); 5,000-view tag <= 250 ms {'met' if gen <= 250 else 'MISSED'} ({gen:.0f} ms)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
