"""Benchmark: all-tag localization on a synthetic map (issue 2).

N viewpoints (N in 1k, 2k, 5k, 10k) stand at random over a 20 x 20 m area (camera height
1.2-1.8 m, random yaw, pitch within +-0.3 rad), 640x480, fx = fy = 525, near 0.2 m, far 3 m.
1000 tags, each a random point in the area (z 0.3-2.7 m), given to exactly the viewpoints whose
frustum contains the point. Prints per N: (tag, viewpoint) pairs, wall and CPU time of
``localize_all`` (CPU time is what a shared machine's load does not inflate),
its peak traced memory (tracemalloc, a second run), ratios to N = 1k, and bytes of the tag map on
disk and in memory per viewpoint. Targets: 1k x 1000 tags <= 10 s; time near linear in pairs;
peak < 4 GB at 10k.

    .venv/bin/python benchmarks/bench_localize.py [--quick] [--tags 1000] [--no-memory]
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_authors_voting import FAR  # noqa: E402
from bench_authors_voting import synthetic_map as _synthetic_map  # noqa: E402

from tagmap.localization import LocalizationOptions, localize_all  # noqa: E402
from tagmap.mapdir import artifacts  # noqa: E402
from tagmap.tag_map import TagMap  # noqa: E402

AREA_M = 20.0


def synthetic_map(n_viewpoints: int, n_tags: int = 1000, seed: int = 0) -> TagMap:
    """``bench_authors_voting.synthetic_map`` over this benchmark's larger area (20 x 20 m)."""
    return _synthetic_map(n_viewpoints, n_tags, area_m=AREA_M, seed=seed)


def bench_one(n: int, n_tags: int, memory: bool) -> dict:
    tm = synthetic_map(n, n_tags)
    params = LocalizationOptions()
    gc.collect()
    t0, c0 = time.perf_counter(), time.process_time()
    proposals = localize_all(tm, params)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    peak = float("nan")
    if memory:
        gc.collect()
        tracemalloc.start()
        localize_all(tm, params)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    with tempfile.TemporaryDirectory() as d:
        artifacts.save_map(d, tm)
        disk = artifacts.disk_bytes(d)["total"]
    mem = tm.nbytes()["total"]
    return {
        "n": n,
        "pairs": tm.n_pairs,
        "tags_with_views": len(tm.tag_counts()),
        "proposals": proposals.num_rows,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "peak_bytes": peak,
        "disk_per_view": disk / n,
        "mem_per_view": mem / n,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only N = 1k and 2k")
    ap.add_argument("--tags", type=int, default=1000)
    ap.add_argument("--no-memory", action="store_true", help="skip the tracemalloc run (halves the time)")
    args = ap.parse_args(argv)
    sizes = [1000, 2000] if args.quick else [1000, 2000, 5000, 10000]
    rows = []
    print(
        f"# localize_all: {args.tags} tags, 640x480 f=525 far {FAR} m, {AREA_M:.0f}x{AREA_M:.0f} m, "
        f"voxel {LocalizationOptions().voxel_size_m} m",
        flush=True,
    )
    header = (
        f"{'N':>6} {'pairs':>8} {'props':>6} {'time_s':>8} {'cpu_s':>7} {'x_time':>7} {'x_pairs':>7} "
        f"{'peak_MB':>8} {'disk_B/view':>11} {'mem_B/view':>10}"
    )
    print(header, flush=True)
    for n in sizes:
        r = bench_one(n, args.tags, not args.no_memory)
        rows.append(r)
        base = rows[0]
        print(
            f"{r['n']:>6} {r['pairs']:>8} {r['proposals']:>6} {r['seconds']:>8.2f} {r['cpu_seconds']:>7.2f} "
            f"{r['seconds'] / base['seconds']:>7.2f} {r['pairs'] / base['pairs']:>7.2f} "
            f"{r['peak_bytes'] / 2**20:>8.1f} {r['disk_per_view']:>11.1f} {r['mem_per_view']:>10.1f}",
            flush=True,
        )
    ok_time = rows[0]["seconds"] <= 10.0
    print(f"# target 1k x {args.tags} tags <= 10 s: {'met' if ok_time else 'MISSED'} ({rows[0]['seconds']:.2f} s)")
    if not args.no_memory:
        peak = max(r["peak_bytes"] for r in rows)
        print(f"# peak traced memory {peak / 2**30:.2f} GB (target < 4 GB at 10k)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
