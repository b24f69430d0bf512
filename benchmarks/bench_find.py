"""Benchmark: `tagmap find` (and `tagmap catalog`) over 1,000 generated small maps (issue 9).

Each map is a room of 6 x 4 m seen by 20 cameras at 1.4 m looking inwards (320x240, fx = fy = 260,
far 4 m), with 12 tags drawn from a vocabulary of 40 household names (each seen by 4-10 of the
cameras) and a manifest; 90 % of the maps have proposals.parquet, 10 %
do not and are localized on the fly by find (the others hold synthetic boxes: the benchmark
times reading and matching, not their content). One map in three has a 'fridge' and a 'microwave'.
Prints the median wall time (over --repeat runs) of find, of find --near (Euclidean: the maps have
no pose graph), of a fresh `tagmap find --json` process, and of the catalog, with maps per second.
Generation is not timed.

    .venv/bin/python benchmarks/bench_find.py [--maps 1000] [--repeat 3] [--quick] [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tagmap.mapdir import artifacts  # noqa: E402
from tagmap.tag_map import TagMap  # noqa: E402
from tagmap.viewpoints import ViewpointTable, look_at  # noqa: E402

VOCABULARY = [
    "fridge",
    "microwave",
    "oven",
    "sink",
    "chair",
    "table",
    "sofa",
    "bed",
    "lamp",
    "television",
    "desk",
    "bookshelf",
    "plant",
    "window",
    "door",
    "rug",
    "dresser",
    "mirror",
    "toilet",
    "bathtub",
    "shower",
    "cabinet",
    "stool",
    "armchair",
    "pillow",
    "blanket",
    "curtain",
    "clock",
    "picture frame",
    "vase",
    "laptop",
    "keyboard",
    "monitor",
    "printer",
    "trash can",
    "fan",
    "radiator",
    "shelf",
    "box",
    "basket",
]
N_VIEWS = 20


def room_viewpoints(rng: np.random.Generator) -> ViewpointTable:
    n = N_VIEWS
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n + rng.uniform(-0.1, 0.1)
        c = np.array([3.0 + 2.2 * np.cos(a), 2.0 + 1.4 * np.sin(a), 1.4])
        target = np.array([3.0, 2.0, 0.8]) + rng.uniform(-0.8, 0.8, 3) * [1, 1, 0.3]
        poses.append(look_at(c, target - c))
    return ViewpointTable(
        viewpoint_id=[f"v{i:02d}" for i in range(n)],
        image_path=[f"images/{i:02d}.png" for i in range(n)],
        T_world_cam=np.stack(poses),
        fx=np.full(n, 260.0),
        fy=np.full(n, 260.0),
        cx=np.full(n, 160.0),
        cy=np.full(n, 120.0),
        width=np.full(n, 320),
        height=np.full(n, 240),
        near_m=np.full(n, 0.2),
        far_m=np.full(n, 4.0),
        depth_mean_m=np.full(n, 2.0),
        depth_median_m=np.full(n, 2.0),
        depth_p80_m=np.full(n, 3.0),
        kept=np.ones(n, bool),
        filter_reason=[None] * n,
    )


def synthetic_proposals(tags: list[str], views: dict, rng: np.random.Generator) -> pa.Table:
    """1-3 boxes per tag inside the room, votes falling with rank (as proposals.parquet holds them)."""
    cols: dict[str, list] = {
        k: []
        for k in ("tag", "proposal_id", "votes", "level", "n_voxels", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
    }
    for t in tags:
        for k in range(int(rng.integers(1, 4))):
            size = rng.uniform(0.3, 1.5, 3)
            lo = rng.uniform([0, 0, 0], [6, 4, 2.5] - size)
            cols["tag"].append(t)
            cols["proposal_id"].append(f"{t}#{k}")
            cols["votes"].append(max(1, len(views[t]) - 2 * k))
            cols["level"].append(0.75 - 0.25 * k)
            cols["n_voxels"].append(int(np.prod(np.ceil(size / 0.2))))
            for c, v in zip(("xmin", "ymin", "zmin", "xmax", "ymax", "zmax"), np.r_[lo, lo + size]):
                cols[c].append(float(v))
    return pa.table(cols)


def generate(root: Path, n_maps: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    stats = {"with_proposals": 0, "without": 0, "fridge": 0}
    for i in range(n_maps):
        vt = room_viewpoints(rng)
        tags = list(rng.choice(VOCABULARY[2:], size=10, replace=False))
        if i % 3 == 0:
            tags += ["fridge", "microwave"]
            stats["fridge"] += 1
        else:
            tags += list(rng.choice(VOCABULARY[2:], size=2, replace=False))
        views = {}
        for t in set(tags):
            start = int(rng.integers(0, N_VIEWS))
            k = int(rng.integers(4, 11))
            views[t] = [f"v{(start + j) % N_VIEWS:02d}" for j in range(k)]
        tm = TagMap.from_dict(vt, views)
        d = root / f"building{i // 100:02d}" / f"scan{i:04d}"
        artifacts.save_map(d, tm, artifacts.build_manifest())
        if i % 10 != 9:
            artifacts.write_proposals(d / artifacts.PROPOSALS_FILE, synthetic_proposals(sorted(views), views, rng))
            stats["with_proposals"] += 1
        else:
            stats["without"] += 1
    return stats


def timed(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (medians)")
    parser.add_argument("--quick", action="store_true", help="200 maps, one run each")
    parser.add_argument("--keep", metavar="DIR", help="generate the maps into DIR and keep them")
    args = parser.parse_args(argv)
    n_maps, repeat = (200, 1) if args.quick else (args.maps, args.repeat)
    from tagmap.collection import catalog, find

    tmp = None
    if args.keep:
        root = Path(args.keep)
    else:
        tmp = tempfile.mkdtemp(prefix="bench_find_")
        root = Path(tmp)
    try:
        t0 = time.perf_counter()
        stats = generate(root, n_maps)
        print(
            f"generated {n_maps} maps ({stats['with_proposals']} with proposals.parquet, {stats['without']} "
            f"without; {stats['fridge']} with fridge and microwave) in {time.perf_counter() - t0:.1f} s (not timed)"
        )
        rows = []
        t, res = timed(lambda: find(root, "fridge"), repeat)
        rows.append(
            (
                "find ROOT fridge",
                t,
                f"{len(res.matches)} proposals in {res.n_maps_with_tag} maps, {res.n_localized} localized on the fly",
            )
        )
        t, res = timed(lambda: find(root, "FRIDGE", near="microwave", within_m=2.0), repeat)
        rows.append(("find ROOT FRIDGE --near microwave --within-m 2", t, f"{len(res.matches)} proposals (euclidean)"))
        t, res = timed(lambda: find(root, "piano"), repeat)
        rows.append(("find ROOT piano (in no map)", t, f"{len(res.matches)} proposals"))
        exe = Path(sys.executable).with_name("tagmap")
        t, proc = timed(
            lambda: subprocess.run([str(exe), "find", str(root), "fridge", "--json"], capture_output=True), repeat
        )
        rows.append(("tagmap find ROOT fridge --json (fresh process)", t, f"exit {proc.returncode}"))
        t, (table, info) = timed(lambda: catalog(root), 1)
        rows.append(("catalog ROOT (one run)", t, f"{table.num_rows} rows, {info['n_localized']} maps localized"))
        print(f"\n{n_maps} maps, median of {repeat} run(s):")
        print(f"{'what':<50} {'wall s':>8} {'maps/s':>8}  result")
        for what, sec, note in rows:
            print(f"{what:<50} {sec:>8.2f} {n_maps / sec:>8.0f}  {note}")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
