"""Benchmark: `tagmap localize MAP --all` against a re-implementation of the authors' localization (issue 12).

The authors' pipeline (Zhang et al., Tag Map, CoRL 2024; facts in the project's notes, written from
the paper and that description, not from their code):

1. per tag, a Python loop over its viewpoints: the frustum's 8 corners (near plane and far plane of
   a pinhole frustum symmetric about the optical axis, hfov = 2 atan(W / 2 fx)), their axis-aligned
   box, a lattice of points ``lo + s k`` over that box (anchored at the box's own corner, not at the
   world grid), and a test of every lattice point: ``|atan(x / (z + 1e-6))| < hfov / 2``, the same
   for y, ``near < z < far`` (camera frame, all strict);
2. the inside points of all its viewpoints concatenated, ``floor(p / s)`` as int32 keys,
   ``np.unique(axis=0, return_counts=True)``: the counts are the votes, the voxel centres
   ``(key + 0.5) s``;
3. for each level in 0, 0.25, 0.5, 0.75 (stopping at the first empty one): the voxels with
   ``votes / max >= level``, Open3D ``cluster_dbscan(eps=0.4, min_points=5)`` on their centres, one
   axis-aligned box per cluster (zero-extent axes padded by half a voxel), confidence
   ``max(1, ceil(level * max))``;
4. containment suppression (a box that contains a box of a strictly higher level goes).

``--all`` is a Python loop over tags. The map: N viewpoints (default 1,000) at random over a
9 x 9 m area (640x480, f = 525, near 0.2 m, far 3 m), 1,000 point tags each given to exactly the
viewpoints whose frustum holds its point: about 32 viewpoints per tag.

Printed: the whole-process time of ``tagmap localize MAP --all --preset paper`` (a fresh process:
imports, load, frustum index, all tags, writing proposals.parquet; the authors' algorithm is the
paper's, so the comparison is in paper mode), its user+system CPU time and peak RSS, tagmap's
in-process ``localize_all`` (1 and 2 workers) and the reference implementation, the same for
issue 13's defaults (peaks suppression, eps rule "<"), the authors' re-implementation in this
process, and the ratios;
medians over ``--runs`` runs; then how the authors' best proposal of each tag compares with ours
(the two sample different points of each voxel, so boxes may differ by about a voxel per face and
votes by the frusta whose border crosses a voxel).

    .venv/bin/python benchmarks/bench_authors_voting.py [--quick] [--runs 3] [--authors-tags N]
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tagmap.localization.options import LocalizationOptions as LocalizationParams  # noqa: E402
from tagmap.localization.proposals import localize_all  # noqa: E402
from tagmap.mapdir import artifacts  # noqa: E402
from tagmap.tag_map import TagMap  # noqa: E402
from tagmap.viewpoints import ViewpointTable  # noqa: E402
from tests.localization_reference import ReferenceEngine  # noqa: E402  (the oracle, in the tests)

WIDTH, HEIGHT, F, FAR, NEAR = 640, 480, 525.0, 3.0, 0.2
AREA_M = 9.0  # 1,000 views over 9 x 9 m: about 32 viewpoints per point tag


# --- the map ------------------------------------------------------------------------------------------------
def look_poses(centres: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Camera-to-world OpenCV poses looking along (yaw, pitch), world +z up, no roll."""
    f = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], axis=1)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(f, right)
    T = np.tile(np.eye(4), (len(centres), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = right, down, f, centres
    return T


def synthetic_map(
    n_views: int, n_tags: int = 1000, area_m: float = AREA_M, generic: int = 0, generic_views: int = 5000, seed: int = 0
) -> TagMap:
    """Random viewpoints over ``area_m`` squared; ``n_tags`` point tags (``tagNNNN``), each given to
    the viewpoints whose frustum holds its point; plus ``generic`` tags (``generic0``, ...) each
    seen by ``generic_views`` random viewpoints (like RAM's "floor", "wall")."""
    rng = np.random.default_rng(seed)
    centres = np.column_stack([rng.uniform(0, area_m, (n_views, 2)), rng.uniform(1.2, 1.8, n_views)])
    T = look_poses(centres, rng.uniform(-np.pi, np.pi, n_views), rng.uniform(-0.3, 0.3, n_views))
    n = n_views
    vt = ViewpointTable(
        viewpoint_id=[f"v{i:05d}" for i in range(n)],
        image_path=[f"images/{i:05d}.png" for i in range(n)],
        T_world_cam=T,
        fx=np.full(n, F),
        fy=np.full(n, F),
        cx=np.full(n, WIDTH / 2),
        cy=np.full(n, HEIGHT / 2),
        width=np.full(n, WIDTH),
        height=np.full(n, HEIGHT),
        near_m=np.full(n, NEAR),
        far_m=np.full(n, FAR),
        depth_mean_m=np.full(n, 2.0),
        depth_median_m=np.full(n, 2.0),
        depth_p80_m=np.full(n, FAR),
        kept=np.ones(n, bool),
        filter_reason=[None] * n,
    )
    points = np.column_stack([rng.uniform(0, area_m, (n_tags, 2)), rng.uniform(0.3, 2.7, n_tags)])
    tag_idx, view_idx = [], []
    for a in range(0, n, 500):
        Tc = T[a : a + 500]
        R, t = Tc[:, :3, :3], Tc[:, :3, 3]
        cam = np.einsum("vji,vpj->vpi", R, points[None, :, :] - t[:, None, :])
        z = cam[..., 2]
        zs = np.where(z > 0, z, 1)
        u = F * cam[..., 0] / zs + WIDTH / 2
        v = F * cam[..., 1] / zs + HEIGHT / 2
        inside = (z >= NEAR) & (z <= FAR) & (u >= 0) & (u <= WIDTH) & (v >= 0) & (v <= HEIGHT)
        vi, pi = np.nonzero(inside)
        view_idx.append(vi + a)
        tag_idx.append(pi)
    view_idx, tag_idx = np.concatenate(view_idx), np.concatenate(tag_idx)
    names = np.array([f"tag{i:04d}" for i in range(n_tags)], dtype=object)
    tags = list(names[tag_idx])
    vids = list(vt.viewpoint_id[view_idx])
    conf = list(rng.uniform(0.3, 1.0, len(tag_idx)))
    for g in range(generic):
        pick = np.sort(rng.choice(n, min(generic_views, n), replace=False))
        tags += [f"generic{g}"] * len(pick)
        vids += list(vt.viewpoint_id[pick])
        conf += list(rng.uniform(0.3, 1.0, len(pick)))
    return TagMap(vt, tags, vids, conf)


# --- the authors' localization, re-implemented -----------------------------------------------------------------
def authors_frustum_points(T: np.ndarray, fx: float, fy: float, w: int, h: int, near: float, far: float, s: float):
    """Lattice points of one viewpoint's frustum box that pass the angle and depth tests (world, (m, 3))."""
    hfov = 2.0 * math.atan(w / (2.0 * fx))
    vfov = 2.0 * math.atan(h / (2.0 * fy))
    tx, ty = math.tan(hfov / 2), math.tan(vfov / 2)
    R, t = T[:3, :3], T[:3, 3]
    dirs = np.array([[-tx, -ty, 1.0], [tx, -ty, 1.0], [-tx, ty, 1.0], [tx, ty, 1.0]])
    corners = np.concatenate([dirs * near, dirs * far]) @ R.T + t  # depth along the optical axis
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    n = np.ceil((hi - lo) / s).astype(int)
    axes = [lo[a] + s * np.arange(n[a]) for a in range(3)]
    gx, gy, gz = np.meshgrid(*axes)  # default 'xy' indexing: the order does not matter
    p = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    q = (p - t) @ R  # R^T (p - t), row-wise
    zq = q[:, 2]
    inside = (np.abs(np.arctan(q[:, 0] / (zq + 1e-6))) < hfov / 2) & (
        np.abs(np.arctan(q[:, 1] / (zq + 1e-6))) < vfov / 2
    )
    inside &= (zq > near) & (zq < far)
    return p[inside]


def authors_boxes(centres: np.ndarray, eps: float, min_points: int, s: float):
    """Open3D DBSCAN of voxel centres, one (lo, hi, n_points) per cluster in label order."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
    labels = np.asarray(pc.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False))
    out = []
    for c in range(int(labels.max()) + 1 if len(labels) else 0):
        pts = centres[labels == c]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        ext = hi - lo
        if np.prod(ext) == 0:  # zero volume: pad only the zero-extent axes by half a voxel
            lo = np.where(ext == 0, lo - s / 2, lo)
            hi = np.where(ext == 0, hi + s / 2, hi)
        out.append((lo, hi, len(pts)))
    return out


def authors_localize_tag(vt: ViewpointTable, rows: np.ndarray, params: LocalizationParams) -> list[dict]:
    """The authors' proposals of one tag: dicts with votes (their confidence), level, lo, hi, n_voxels."""
    s = params.voxel_size_m
    parts = []
    for r in rows:  # the authors' per-viewpoint loop
        far = float(min(vt.far_m[r], params.far_cap_m)) if np.isfinite(vt.far_m[r]) else params.far_cap_m
        near = float(vt.near_m[r])
        if far <= near:
            continue
        parts.append(
            authors_frustum_points(
                vt.T_world_cam[r], float(vt.fx[r]), float(vt.fy[r]), int(vt.width[r]), int(vt.height[r]), near, far, s
            )
        )
    if not parts:
        return []
    keys = np.floor(np.concatenate(parts) / s).astype(np.int32)
    if len(keys) == 0:
        return []
    voxels, counts = np.unique(keys, axis=0, return_counts=True)
    score = counts / counts.max()
    found = []
    for level in params.levels:
        sel = score >= level
        if not sel.any():
            break
        conf = 1 if level == 0 else int(math.ceil(level * counts.max()))
        for lo, hi, n in authors_boxes((voxels[sel] + 0.5) * s, params.dbscan_eps_m, params.dbscan_min_samples, s):
            found.append({"votes": conf, "level": level, "lo": lo, "hi": hi, "n_voxels": n})
    # suppression: level descending (stable); a later box that contains an earlier one of another level goes
    order = sorted(range(len(found)), key=lambda i: -found[i]["level"])
    found = [found[i] for i in order]
    removed = [False] * len(found)
    for i in range(len(found)):
        for j in range(i + 1, len(found)):
            if removed[j] or found[j]["level"] == found[i]["level"]:
                continue
            if np.all(found[j]["lo"] <= found[i]["lo"]) and np.all(found[j]["hi"] >= found[i]["hi"]):
                removed[j] = True
    return [f for f, gone in zip(found, removed) if not gone]


def authors_localize_all(tm: TagMap, params: LocalizationParams, tags: list[str]) -> dict[str, list[dict]]:
    out = {}
    for t in tags:  # the authors' per-tag loop
        rows = tm.observations(t, kept_only=True).rows
        out[t] = authors_localize_tag(tm.viewpoints, rows, params)
    return out


# --- comparison ----------------------------------------------------------------------------------------------
def best_of_authors(props: list[dict]) -> dict | None:
    """Their highest-confidence proposal (ties: more voxels, then lower corner), as ours rank."""
    if not props:
        return None
    return min(props, key=lambda p: (-p["votes"], -p["n_voxels"], p["lo"][2], p["lo"][1], p["lo"][0]))


def compare_best(ours, theirs: dict[str, list[dict]], s: float) -> dict:
    top = {r["tag"]: r for r in ours.to_pylist() if r["proposal_id"].endswith("#0")}
    face, centre, dv, rel_dv, missing = [], [], [], [], 0
    for t, props in theirs.items():
        b = best_of_authors(props)
        o = top.get(t)
        if b is None or o is None:
            missing += (b is None) != (o is None)
            continue
        lo = np.array([o["xmin"], o["ymin"], o["zmin"]])
        hi = np.array([o["xmax"], o["ymax"], o["zmax"]])
        face.append(max(np.abs(lo - b["lo"]).max(), np.abs(hi - b["hi"]).max()) / s)
        centre.append(np.linalg.norm((lo + hi) / 2 - (b["lo"] + b["hi"]) / 2))
        dv.append(abs(int(o["votes"]) - int(b["votes"])))
        rel_dv.append(abs(int(o["votes"]) - int(b["votes"])) / max(int(o["votes"]), 1))
    face, centre, dv, rel_dv = map(np.asarray, (face, centre, dv, rel_dv))
    return {
        "tags": len(face),
        "missing": missing,
        "votes_equal": float(np.mean(dv == 0)) if len(dv) else float("nan"),
        "votes_absdiff_max": int(dv.max()) if len(dv) else 0,
        "votes_reldiff_median": float(np.median(rel_dv)) if len(dv) else float("nan"),
        "face_voxels_median": float(np.median(face)) if len(face) else float("nan"),
        "face_voxels_p90": float(np.percentile(face, 90)) if len(face) else float("nan"),
        "face_within_1": float(np.mean(face <= 1 + 1e-9)) if len(face) else float("nan"),
        "face_within_2": float(np.mean(face <= 2 + 1e-9)) if len(face) else float("nan"),
        "centre_m_median": float(np.median(centre)) if len(centre) else float("nan"),
        "centre_m_p90": float(np.percentile(centre, 90)) if len(centre) else float("nan"),
    }


# --- timing --------------------------------------------------------------------------------------------------
_PEAK_SCRIPT = (
    "import sys; from tagmap.cli import main; rc = main(sys.argv[1:]); "
    "print([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0]); sys.exit(rc)"
)


def peak_rss_mib(map_dir: Path, preset: str | None) -> float:
    """Peak RSS (VmHWM) of `tagmap localize MAP --all --workers 1` as the process itself reports it
    (``ru_maxrss`` of a child counts the forking parent's pages before exec: this benchmark's own)."""
    cmd = [sys.executable, "-c", _PEAK_SCRIPT, "localize", str(map_dir), "--all", "--workers", "1"]
    cmd += ["--preset", preset] if preset else []
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return int(out.stdout.split()[-1]) / 1024


def whole_process(map_dir: Path, workers: int | None, preset: str | None = "paper") -> tuple[float, float]:
    """(wall s, user+sys CPU s) of a fresh `tagmap localize MAP --all` process (its forked workers
    included: ``os.wait4`` reports the child and the descendants it waited for)."""
    exe = Path(sys.executable).with_name("tagmap")
    cmd = [str(exe), "localize", str(map_dir), "--all"] + ([] if workers is None else ["--workers", str(workers)])
    cmd += ["--preset", preset] if preset else []
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}")
    return wall, usage.ru_utime + usage.ru_stime


def _cpu() -> float:
    """User + system CPU seconds of this process and its finished children (forked workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def timed(fn, runs: int) -> tuple[float, float, object]:
    """(median wall, median CPU incl. forked workers, last result) over ``runs`` calls."""
    walls, cpus, out = [], [], None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), _cpu()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(_cpu() - c0)
    return float(np.median(walls)), float(np.median(cpus)), out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the authors' code on 100 tags (its time scaled to all)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--views", type=int, default=1000)
    ap.add_argument("--authors-tags", type=int, default=None, help="run the authors' code on every k-th tag only")
    args = ap.parse_args(argv)
    import open3d  # noqa: F401  (imported before timing: the authors' DBSCAN)

    params = LocalizationParams.preset("paper")  # the authors' algorithm: the comparison is in paper mode
    defaults = LocalizationParams()  # issue 13's defaults (peaks, eps rule "<", room tags): timed too
    tm = synthetic_map(args.views)
    tags = tm.unique_tags()
    n_auth = args.authors_tags or (100 if args.quick else len(tags))
    step = max(1, len(tags) // n_auth)
    auth_tags = tags[::step]
    per_tag = np.mean([len(tm.observations(t).rows) for t in tags])
    print(
        f"# map: {args.views} views, {len(tags)} tags, {per_tag:.1f} views per tag, {tm.n_pairs} pairs; "
        f"{args.runs} runs, medians; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as d:
        map_dir = Path(d) / "map"
        artifacts.save_map(map_dir, tm)
        whole = {}
        for key, workers, preset in ((None, None, "paper"), (1, 1, "paper"), ("default", None, None)):
            runs = [whole_process(map_dir, workers, preset) for _ in range(args.runs)]
            whole[key] = tuple(float(np.median([r[k] for r in runs])) for k in range(2))
        peak = {"paper": peak_rss_mib(map_dir, "paper"), "default": peak_rss_mib(map_dir, None)}
        loaded = artifacts.load_map(map_dir)
    ours1 = timed(lambda: localize_all(loaded, params, workers=1), args.runs)
    ours2 = timed(lambda: localize_all(loaded, params, workers=2), args.runs)
    ref = timed(lambda: localize_all(loaded, params, engine=ReferenceEngine()), args.runs)
    same = ref[2].equals(ours1[2]) and ref[2].equals(ours2[2])
    dflt = timed(lambda: localize_all(loaded, defaults, workers=1), args.runs)
    dflt_ref = timed(lambda: localize_all(loaded, defaults, engine=ReferenceEngine()), args.runs)
    same_default = dflt[2].equals(dflt_ref[2])
    # the authors' code: every run on the same tags; scaled to all tags when run on a subset
    auth = timed(lambda: authors_localize_all(loaded, params, auth_tags), args.runs)
    scale = len(tags) / len(auth_tags)
    auth_wall, auth_cpu = auth[0] * scale, auth[1] * scale
    rows = [
        ("paper: tagmap localize --all --preset paper, whole process", whole[None][0], whole[None][1]),
        ("paper: the same, --workers 1", whole[1][0], whole[1][1]),
        ("paper: localize_all in process, 1 worker", ours1[0], ours1[1]),
        ("paper: localize_all in process, 2 workers", ours2[0], ours2[1]),
        ("paper: reference implementation in process", ref[0], ref[1]),
        ("defaults: tagmap localize --all, whole process", whole["default"][0], whole["default"][1]),
        ("defaults: localize_all in process, 1 worker", dflt[0], dflt[1]),
        ("defaults: reference implementation in process", dflt_ref[0], dflt_ref[1]),
        (
            f"authors' re-implementation in process{'' if scale == 1 else f' ({len(auth_tags)} tags x {scale:.0f})'}",
            auth_wall,
            auth_cpu,
        ),
    ]
    print(f"{'what':<62} {'wall_s':>8} {'cpu_s':>8} {'authors/this (wall)':>20}")
    for name, wall, cpu in rows:
        print(f"{name:<62} {wall:>8.2f} {cpu:>8.2f} {auth_wall / wall:>20.1f}")
    print(
        f"# ratio authors / whole process (auto workers): {auth_wall / whole[None][0]:.1f}x wall "
        f"(target >= 20x); CPU: authors {auth_cpu:.1f} s vs whole process {whole[None][1]:.2f} s "
        f"({auth_cpu / whole[None][1]:.1f}x)"
    )
    print(
        f"# peak RSS of the whole process (--workers 1, VmHWM): {peak['paper']:.0f} MiB paper, "
        f"{peak['default']:.0f} MiB defaults; fast path == reference "
        f"table: paper {same}, defaults {same_default}; fast vs reference in process: paper "
        f"{ref[0] / ours1[0]:.1f}x, defaults {dflt_ref[0] / dflt[0]:.1f}x"
    )
    cmp = compare_best(ours1[2], auth[2], params.voxel_size_m)
    print(
        f"# best proposals, ours vs the authors' ({cmp['tags']} tags, {cmp['missing']} with a proposal on one side "
        f"only): votes equal {cmp['votes_equal']:.0%} (max |diff| {cmp['votes_absdiff_max']}, median relative "
        f"{cmp['votes_reldiff_median']:.1%}); box faces within 1 voxel {cmp['face_within_1']:.0%}, within 2 "
        f"{cmp['face_within_2']:.0%} (median {cmp['face_voxels_median']:.1f}, p90 {cmp['face_voxels_p90']:.1f} "
        f"voxels); centre distance median {cmp['centre_m_median']:.2f} m, p90 {cmp['centre_m_p90']:.2f} m"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
