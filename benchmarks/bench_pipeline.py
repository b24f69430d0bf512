"""Benchmark: whole builds against a baseline commit, per-stage times beside their floors, and
peak memory over the process tree (issue 18).

    .venv/bin/python benchmarks/bench_pipeline.py [--quick] [--repeat 3] [--baseline 9ff4537]
        [--parts builds,floors,sfm,rss] [--builds 7scenes,photos] [--rss-frames 200,2000] [--keep DIR]

Parts (``--parts``, all by default):

- ``builds``: the plain command (``luigi --module pipeline BuildTagMap --scene-dir S --out-dir O
  --local-scheduler``) on (a) the 200 7-Scenes redkitchen frames, given poses + depth, and (b) the
  25 Mip-NeRF 360 kitchen photos (SfM; ``--scale 1`` in both arms, no depth), each built from
  scratch by this tree and by the baseline commit (its source from ``git archive`` into a
  temporary folder outside the repository, run with the same interpreter), the two arms
  interleaved run by run, medians of ``--repeat``; wall time, per-stage seconds (build log),
  peak RSS summed over the build's process tree (sampled every 50 ms) and, for this tree, each
  stage's own peak (build log); the speed-up; the maps' top-10 tags side by side.
- ``floors``: this tree's stages beside what they cannot beat, on the 7-Scenes map of ``builds``:
  the tagger's batched forward passes over the frames the stage tagged (inputs prepared
  beforehand), TSDF integration alone (depth and colour decoded beforehand), and on the photos
  pycolmap's extraction, matching and mapping alone with the poses stage's own settings.
- ``sfm``: SfM on 7-Scenes images (+ depth for scale) with this tree's settings against pycolmap's
  own defaults on the same images in the same run: frames registered, median camera-centre
  error after a similarity fit to the ground truth, seconds.
- ``rss``: builds of a generated apartment at ``--rss-frames`` frames (keyframes off, the default
  tagger), peak RSS over the process tree: it must not grow with the frames.

``--quick`` (one command to check the benchmark works): 40 7-Scenes frames, the 17 TUM office
photos instead of the kitchen's, 20 SfM frames, apartments of 60 and 240 frames, one run. The machine's load average is
printed beside every timing; the figures in docs/pipeline.md come from a full run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
KITCHEN_7S = SHARED / "7scenes_redkitchen_tsdf_subset"
PHOTOS = SHARED / "mipnerf360_kitchen_vggsfm" / "images"
QUICK_PHOTOS = SHARED / "tum_fr3_office_superglue" / "rgb"  # 17 photos of 640x480: SfM in a minute
BASELINE = "9ff4537"  # main's HEAD when issue 18 started
FLOORS = REPO / "benchmarks" / "pipeline_floors.py"


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load {a:.1f} {b:.1f} {c:.1f}"


# --- process-tree memory ------------------------------------------------------------------------
def _tree_rss_kb(root: int) -> int:
    """Sum of VmRSS over ``root`` and its descendants (Linux /proc)."""
    parent: dict[int, int] = {}
    rss: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/status") as fh:
                fields = dict(line.split(":", 1) for line in fh if ":" in line)
        except OSError:
            continue
        parent[int(d)] = int(fields.get("PPid", "0").strip() or 0)
        rss[int(d)] = int(fields.get("VmRSS", "0 kB").split()[0]) if "VmRSS" in fields else 0
    tree, todo = {root}, [root]
    children: dict[int, list[int]] = {}
    for pid, ppid in parent.items():
        children.setdefault(ppid, []).append(pid)
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in tree:
                tree.add(c)
                todo.append(c)
    return sum(rss.get(p, 0) for p in tree)


class TreeRss:
    """Peak of the summed RSS of a process tree, sampled in a thread every ``interval`` s."""

    def __init__(self, pid: int, interval: float = 0.05) -> None:
        self.pid, self.interval, self.peak_kb = pid, interval, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_kb = max(self.peak_kb, _tree_rss_kb(self.pid))
            self._stop.wait(self.interval)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.peak_kb / 1024.0


# --- builds ---------------------------------------------------------------------------------------
def baseline_tree(commit: str, dest: Path) -> Path:
    """The baseline commit's source (``git archive``) under ``dest``: outside the repository's files."""
    tar = subprocess.run(["git", "-C", str(REPO), "archive", commit], check=True, capture_output=True).stdout
    dest.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    _dist_info(dest)
    return dest


def _dist_info(tree: Path) -> None:
    """Package metadata with the baseline's own entry points, at the head of its ``PYTHONPATH``:
    plugins are found through entry points, and the interpreter's installed metadata (this
    tree's) names readers the baseline does not have (its builds failed: no tagmap.readers.hloc)."""
    import tomllib

    project = tomllib.loads((tree / "pyproject.toml").read_text())["project"]
    info = tree / f"tagmap-{project['version']}.dist-info"
    info.mkdir(exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: tagmap\nVersion: {project['version']}\n")
    groups = {"console_scripts": project.get("scripts", {}), **project.get("entry-points", {})}
    (info / "entry_points.txt").write_text(
        "".join(f"[{g}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()) + "\n" for g, eps in groups.items())
    )


def build(tree: Path, scene: Path, out: Path, extra: list[str], env: dict[str, str] | None = None) -> dict:
    """One plain ``luigi --module pipeline BuildTagMap`` from scratch with ``tree``'s code."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "luigi", "--module", "pipeline", "BuildTagMap", "--scene-dir", str(scene),
           "--out-dir", str(out), "--local-scheduler", *extra]  # fmt: skip
    full_env = {**os.environ, **(env or {}), "PYTHONPATH": str(tree)}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=tree, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sampler = TreeRss(proc.pid)
    log, _ = proc.communicate()
    wall = time.perf_counter() - t0
    peak = sampler.stop()
    if proc.returncode != 0:
        raise SystemExit(f"build with {tree} failed ({proc.returncode}):\n{log[-4000:]}")
    stages, stage_rss = {}, {}
    for line in (out / "build-log.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e.get("event") == "done" and "seconds" in e:
            stages[e["stage"]] = e["seconds"]
            if "peak_rss_mb" in e:
                stage_rss[e["stage"]] = e["peak_rss_mb"]
    return {"wall": wall, "stages": stages, "peak_tree_mb": peak, "stage_rss": stage_rss, "load": load()}


def top_tags(out: Path, n: int = 10) -> list[tuple[str, int]]:
    import pyarrow.parquet as pq

    tags = pq.read_table(out / "tags.parquet", columns=["tag"]).column("tag").to_pylist()
    counts: dict[str, int] = {}
    for t in tags:
        counts[t] = counts.get(t, 0) + 1
    return sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:n]


def ab(name: str, scene: Path, extra: list[str], trees: dict[str, Path], root: Path, repeat: int) -> dict:
    """The arms interleaved run by run; medians."""
    runs: dict[str, list[dict]] = {arm: [] for arm in trees}
    for r in range(repeat):
        for arm, tree in trees.items():
            res = build(tree, scene, root / f"{name}_{arm}", extra)
            runs[arm].append(res)
            print(f"#   {name} run {r + 1}/{repeat} {arm}: {res['wall']:.1f} s, tree peak {res['peak_tree_mb']:.0f} MB "
                  f"({res['load']})", file=sys.stderr, flush=True)  # fmt: skip
    return runs


def median(values) -> float:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else float("nan")


def print_ab(title: str, runs: dict[str, list[dict]], root: Path, name: str) -> None:
    arms = list(runs)
    stages = sorted({s for arm in arms for r in runs[arm] for s in r["stages"]}, key=_stage_order)
    print(f"\n{title}; medians of {len(runs[arms[0]])} (loads: {'; '.join(r['load'] for r in runs[arms[-1]])})")
    print(f"{'':<22}" + "".join(f"{arm:>16}" for arm in arms) + f"{'x faster':>10}")
    for label, get in [("wall s", lambda r: r["wall"])] + [
        (f"  {s} s", lambda r, s=s: r["stages"].get(s)) for s in stages
    ]:
        vals = [median(get(r) for r in runs[arm]) for arm in arms]
        ratio = vals[0] / vals[-1] if len(vals) == 2 and vals[-1] > 0 else float("nan")
        print(f"{label:<22}" + "".join(f"{v:>16.1f}" for v in vals) + f"{ratio:>10.2f}")
    vals = [median(r["peak_tree_mb"] for r in runs[arm]) for arm in arms]
    print(f"{'peak RSS, tree MB':<22}" + "".join(f"{v:>16.0f}" for v in vals))
    this = arms[-1]
    rss = {s: median(r["stage_rss"].get(s) for r in runs[this]) for s in stages}
    print(f"{'peak RSS per stage':<22} ({this}; the process that ran it) "
          + ", ".join(f"{s} {v:.0f}" for s, v in rss.items() if v == v))  # fmt: skip
    for arm in arms:
        print(f"top-10 tags, {arm}: " + ", ".join(f"{t} {c}" for t, c in top_tags(root / f"{name}_{arm}")))


def _stage_order(stage: str) -> int:
    order = ("ingest", "poses", "keyframes", "mesh", "depth", "tagging", "export", "pose_graph", "proposals")
    return order.index(stage) if stage in order else len(order)


def subset(src: Path, dst: Path, count: int, stride: int) -> Path:
    """A 7-Scenes-style folder of ``count`` frames (every ``stride``-th), linked, not copied."""
    shutil.rmtree(dst, ignore_errors=True)
    (dst / "frames").mkdir(parents=True)
    frames = sorted((src / "frames").glob("frame-*.color.jpg"))[::stride][:count]
    for color in frames:
        stem = color.name.split(".color.")[0]
        for suffix in (".color.jpg", ".depth.png", ".pose.txt"):
            os.symlink(src / "frames" / f"{stem}{suffix}", dst / "frames" / f"{stem}{suffix}")
    for name in ("camera-intrinsics.txt", "gravity-direction.txt"):
        os.symlink(src / name, dst / name)
    return dst


def photo_subset(dst: Path, src: Path, count: int) -> Path:
    shutil.rmtree(dst, ignore_errors=True)
    (dst / "images").mkdir(parents=True)
    for p in sorted(src.iterdir())[:count]:
        os.symlink(p, dst / "images" / p.name)
    return dst


# --- the parts ------------------------------------------------------------------------------------
def part_builds(args, root: Path, trees: dict[str, Path]) -> None:
    n7 = 40 if args.quick else 200
    scene = subset(KITCHEN_7S, root / f"7scenes_{n7}", n7, 200 // n7)
    builds = args.builds.split(",")
    if "7scenes" in builds:
        runs = ab("7scenes", scene, [], trees, root, args.repeat)
        title = f"BuildTagMap, 7-Scenes redkitchen, {n7} frames, given poses + depth, default tagger"
        print_ab(title, runs, root, "7scenes")
    if "photos" not in builds:
        return
    src, n_photos, what = (QUICK_PHOTOS, 17, "TUM fr3 office") if args.quick else (PHOTOS, 25, "Mip-NeRF 360 kitchen")
    photos = photo_subset(root / f"photos_{n_photos}", src, n_photos)
    runs = ab("photos", photos, ["--scale", "1"], trees, root, args.repeat)
    print_ab(f"BuildTagMap, {what}, {n_photos} photos, SfM, --scale 1", runs, root, "photos")
    for arm in trees:
        m = json.loads((root / f"photos_{arm}" / "manifest.json").read_text())["scale"]
        print(f"SfM registered, {arm}: {m.get('n_registered')}/{m.get('n_frames')}")


def part_floors(args, root: Path) -> None:
    out = root / "7scenes_this"
    if not (out / "manifest.json").is_file():
        n7 = 40 if args.quick else 200
        build(REPO, subset(KITCHEN_7S, root / f"7scenes_{n7}", n7, 200 // n7), out, [])
    stages = {e["stage"]: e for e in map(json.loads, (out / "build-log.jsonl").read_text().splitlines())
              if e.get("event") == "done"}  # fmt: skip
    notes = [json.loads(x) for x in (out / "build-log.jsonl").read_text().splitlines()]
    tagging_note = next((e for e in notes if e.get("stage") == "tagging" and "model_s" in e), {})
    threads = next((e["threads"] for e in notes if e.get("stage") == "tagging" and e.get("threads")), 0)
    res = json.loads(_floors("tagging", out, str(threads)))
    print(f"\nstages beside their floors ({load()}), 7-Scenes map of {res['n_frames']} tagged frames:")
    t_stage = stages["tagging"]["seconds"]
    t_loop = tagging_note.get("tagging_s", float("nan"))
    model_s = tagging_note.get("model_s", float("nan"))
    floor = res["forward_s"]
    print(
        f"  tagging stage {t_stage:.1f} s (start-up and model {model_s:.1f} s, tagging loop {t_loop:.1f} s); "
        f"floor: the model's forward passes alone {floor:.1f} s ({res['views']} views of 224 px, "
        f"{res['threads']} torch threads) -> stage {t_stage / floor:.2f}x, loop {t_loop / floor:.2f}x the floor"
    )
    res = json.loads(_floors("tsdf", out))
    t_mesh = stages["mesh"]["seconds"]
    print(f"  mesh stage {t_mesh:.1f} s; floor: TSDF integration alone {res['integrate_s']:.1f} s "
          f"+ mesh extraction {res['extract_s']:.1f} s over {res['n_frames']} frames -> "
          f"{t_mesh / (res['integrate_s'] + res['extract_s']):.2f}x")  # fmt: skip
    photos = root / "photos_this"
    if (photos / "manifest.json").is_file():
        res = json.loads(_floors("sfm", photos))
        p = next(e for e in map(json.loads, (photos / "build-log.jsonl").read_text().splitlines())
                 if e.get("event") == "done" and e["stage"] == "poses")  # fmt: skip
        print(f"  poses stage (SfM) {p['seconds']:.1f} s; floor: pycolmap alone with the stage's settings: extraction "
              f"{res['extract_s']:.1f} s + matching {res['match_s']:.1f} s ({res['matching']}) + mapping "
              f"{res['map_s']:.1f} s = {res['total_s']:.1f} s -> {p['seconds'] / res['total_s']:.2f}x")  # fmt: skip


def _floors(what: str, *args: str | Path) -> str:
    proc = subprocess.run([sys.executable, str(FLOORS), what, *map(str, args)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{FLOORS.name} {what} failed:\n{proc.stderr[-3000:]}")
    return proc.stdout.strip().splitlines()[-1]


def part_sfm(args, root: Path) -> None:
    n = 20 if args.quick else 50
    res = json.loads(_floors("sfm_vs_defaults", KITCHEN_7S, str(n)))
    print(f"\nSfM on {n} 7-Scenes frames (every {200 // n}th; images + depth for the scale), same images, same run "
          f"({load()}):")  # fmt: skip
    print(f"  {'settings':<34} {'registered':>10} {'median centre err':>18} {'seconds':>8}")
    for name, r in res.items():
        err = f"{100 * r['median_centre_error_m']:.1f} cm" if r.get("median_centre_error_m") is not None else "-"
        print(f"  {name:<34} {r['registered']:>6}/{n:<3} {err:>18} {r['seconds']:>8.1f}")


def part_rss(args, root: Path) -> None:
    from tagmap.scenes.procedural import generate_scene

    sizes = [60, 240] if args.quick else [int(x) for x in args.rss_frames.split(",")]
    print(f"\npeak RSS over the process tree, generated apartment (4 rooms, 320x240), keyframes off, "
          f"efficientnet-lite0 ({load()}):")  # fmt: skip
    for n in sizes:
        scene = root / f"apartment_{n}"
        if not (scene / "cameras.json").is_file():
            generate_scene(scene, seed=7, n_rooms=4, n_frames=n, progress=False)
        extra = ["--keyframes", "false", "--tagger", "efficientnet-lite0"]
        res = build(REPO, scene, root / f"apartment_{n}_out", extra)
        per = ", ".join(f"{s} {v:.0f}" for s, v in sorted(res["stage_rss"].items(), key=lambda kv: _stage_order(kv[0])))
        print(f"  {n:>5} frames: tree peak {res['peak_tree_mb']:.0f} MB, {res['wall']:.0f} s; per stage: {per}",
              flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small inputs, one run: check that the benchmark works")
    ap.add_argument("--repeat", type=int, default=3, help="builds per arm (interleaved); medians")
    ap.add_argument("--baseline", default=BASELINE, help="commit to compare with (git archive); 'none' to skip")
    ap.add_argument("--parts", default="builds,floors,sfm,rss")
    ap.add_argument("--rss-frames", default="200,2000")
    ap.add_argument("--builds", default="7scenes,photos", help="which A/B builds the builds part runs")
    ap.add_argument("--keep", default=None, help="keep the scenes and maps in this folder")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat = 1
    if not KITCHEN_7S.is_dir():
        print(f"skipped: {KITCHEN_7S} not found")
        return 0
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    root.mkdir(parents=True, exist_ok=True)
    parts = args.parts.split(",")
    print(f"# bench_pipeline {'--quick ' if args.quick else ''}on {os.cpu_count()} cores, {load()}", flush=True)
    try:
        trees = {"this": REPO}
        if "builds" in parts:
            if args.baseline != "none":
                trees = {args.baseline: baseline_tree(args.baseline, root / "baseline_src"), "this": REPO}
            part_builds(args, root, trees)
        if "floors" in parts:
            part_floors(args, root)
        if "sfm" in parts:
            part_sfm(args, root)
        if "rss" in parts:
            part_rss(args, root)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
