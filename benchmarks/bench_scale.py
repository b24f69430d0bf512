"""Benchmark: metric scale without depth (issue 22) on captures with known ground truth.

    python benchmarks/bench_scale.py [--quick] [--only 7scenes|apartments] [--keep DIR]

SfM runs on colour frames only (depth and poses withheld, ``--scale`` unset: the scale is
estimated from the model's geometry, ``tagmap.sfm.cues``); the error is the estimated metres per
unit over the similarity scale that fits the SfM camera centres to the ground truth, minus one.

- 7-Scenes redkitchen (../shared/data, 200 frames): the 8 interleaved subsets ``i0..i7`` (every
  8th frame from offset k, 25 frames; the development set), and subsets never run while the
  cues were developed (``held out``): the two halves ``h0, h1`` (every 4th frame of frames
  0-99 / 100-199) and thirds ``t0..t2`` (every 3rd frame of 66 consecutive ones). Their frames
  overlap the development subsets' (all 200 were among them), the SfM inputs do not. Each
  twice: intrinsics as the 7-Scenes reader gives them (the nominal K = 585, what a colour-only
  copy ingests with) and estimated by SfM.
- Generated apartments (``generate_apartment(vary_heights=True)``: camera height drawn per seed
  in 1.1-1.8 m, door heights in 1.95-2.2 m), 2 rooms, 30 frames at 320x240, rendered without
  depth, known K: seeds 0-7 (development) and 8-15 (held out). Reported apart from 7-Scenes.

Prints per scene: frames registered, estimated scale, its stated uncertainty, the error, the cues
and the true camera height (apartments; the estimate assumes 1.40 m); then median and worst |error|
per group (refusals are listed, not counted in the error). ``--quick``: 2 + 1 7-Scenes subsets
(nominal K) and 2 + 1 apartments. Figures, not a timed test; prints ``uptime`` load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
SEVENSCENES = SHARED / "7scenes_redkitchen_tsdf_subset"

SEVEN_DEV = [(f"i{k}", slice(k, None, 8)) for k in range(8)]
SEVEN_HELD = [("h0", slice(0, 100, 4)), ("h1", slice(100, 200, 4))] + [
    (f"t{k}", slice(66 * k, 66 * (k + 1), 3)) for k in range(3)
]
APT_DEV, APT_HELD = list(range(8)), list(range(8, 16))


def _sfm(frames, work: Path):
    """(result or None, refusal message or None, seconds)."""
    from tagmap.errors import TagmapError
    from tagmap.sfm import run_sfm
    from tagmap.stages.options import PosesOptions

    t0 = time.perf_counter()
    try:
        result = run_sfm(frames, work, PosesOptions(sfm_max_image_size=640), progress=False)
        return result, None, time.perf_counter() - t0
    except TagmapError as exc:
        return None, str(exc), time.perf_counter() - t0


def _row(name: str, group: str, frames, gt_poses: dict, work: Path, truth_height: float | None = None) -> dict:
    import numpy as np

    from tagmap.sfm import similarity_align

    result, refusal, seconds = _sfm(frames, work)
    row = {"scene": name, "group": group, "frames": len(frames), "seconds": round(seconds, 1)}
    if result is None:
        row["refused"] = refusal
        return row
    ids = sorted(result.poses)
    # SfM's output is already in (estimated) metres: the similarity scale to ground truth is the error factor
    s, _, _ = similarity_align(
        np.array([result.poses[i][:3, 3] for i in ids]), np.array([gt_poses[i][:3, 3] for i in ids])
    )
    metric = result.metric
    row.update(
        registered=result.n_registered,
        scale=metric.metres_per_unit,
        uncertainty=metric.uncertainty,
        error=1.0 / s - 1.0,
        cues=[c.name for c in metric.prior.cues] if metric.prior is not None else [metric.source],
        camera_height_true_m=truth_height,
    )
    return row


def seven_scenes(subsets, intrinsics: str, tmp: Path, group: str) -> list[dict]:
    from tagmap.ingest import ingest_scene

    full = ingest_scene(SEVENSCENES, progress=False)
    rows = []
    for name, sl in subsets:
        sel = full.frames[sl]
        gt = {f.frame_id: f.T_world_cam for f in sel}
        keep_k = intrinsics == "nominal K"
        frames = full.with_frames(
            [replace(f, T_world_cam=None, depth_path=None, intrinsics=f.intrinsics if keep_k else None) for f in sel]
        )
        rows.append(_row(f"7-Scenes {name} ({intrinsics})", group, frames, gt, tmp / f"7s-{name}-{keep_k}"))
        _print(rows[-1])
    return rows


def apartments(seeds, tmp: Path, group: str) -> list[dict]:
    from tagmap.ingest import ingest_scene
    from tagmap.scenes.procedural import generate_apartment, render_walkthrough

    rows = []
    for seed in seeds:
        apt = generate_apartment(seed=seed, n_rooms=2, vary_heights=True)
        scene = render_walkthrough(apt, tmp / f"apt{seed}", n_frames=30, width=320, height=240, progress=False)
        full = ingest_scene(scene, progress=False)
        gt = {f.frame_id: f.T_world_cam for f in full}
        frames = full.with_frames([replace(f, T_world_cam=None, depth_path=None, labels_path=None) for f in full])
        rows.append(_row(f"apartment seed {seed}", group, frames, gt, tmp / f"apt{seed}-sfm", apt.camera_height))
        _print(rows[-1])
    return rows


def _print(r: dict) -> None:
    if "refused" in r:
        reason = r["refused"].split(": ", 1)[-1].split("; pass --scale")[0]  # the cause, without the path and fix
        print(f"  {r['scene']:<34} {r['frames']:>3} frames  REFUSED: {reason[:110]} ({r['seconds']:.0f} s)", flush=True)
        return
    h = ""
    if r["camera_height_true_m"] is not None:
        h = f"  true camera height {r['camera_height_true_m']:.2f} m"
    unc = f"+/- {100 * r['uncertainty']:.0f} %" if r["uncertainty"] is not None else ""
    print(
        f"  {r['scene']:<34} {r['registered']:>3}/{r['frames']:<3} scale {r['scale']:.4g} {unc:<9} "
        f"error {100 * r['error']:+6.1f} %  {'+'.join(r['cues'])}{h}  ({r['seconds']:.0f} s)",
        flush=True,
    )


def _summary(rows: list[dict], label: str) -> None:
    import numpy as np

    est = [abs(r["error"]) for r in rows if "error" in r]
    refused = [r["scene"] for r in rows if "refused" in r]
    if est:
        within = sum(e <= 0.25 for e in est)
        names = f" ({', '.join(refused)})" if refused else ""
        print(
            f"{label}: median |error| {100 * np.median(est):.1f} %, worst {100 * max(est):.1f} % over {len(est)} "
            f"estimates ({within} within 25 %); refused {len(refused)}{names}"
        )
    else:
        print(f"{label}: no estimate; refused {len(refused)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few scenes only (about 2 minutes)")
    parser.add_argument("--only", choices=("7scenes", "apartments"), help="one data set")
    parser.add_argument("--keep", metavar="DIR", help="keep the rendered scenes and SfM folders here")
    parser.add_argument("--json", metavar="FILE", help="also write every row as JSON")
    args = parser.parse_args(argv)
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-scale-"))
    tmp.mkdir(parents=True, exist_ok=True)
    seven_dev, seven_held = (SEVEN_DEV[:2], SEVEN_HELD[:1]) if args.quick else (SEVEN_DEV, SEVEN_HELD)
    apt_dev, apt_held = (APT_DEV[:2], APT_HELD[:1]) if args.quick else (APT_DEV, APT_HELD)
    modes = ("nominal K",) if args.quick else ("nominal K", "K by SfM")
    rows: list[dict] = []
    try:
        if args.only in (None, "7scenes"):
            for mode in modes:
                print(f"7-Scenes colour frames, no depth, {mode}:")
                dev = seven_scenes(seven_dev, mode, tmp, "7-Scenes development")
                held = seven_scenes(seven_held, mode, tmp, "7-Scenes held out")
                _summary(dev, f"7-Scenes ({mode}) development")
                _summary(held, f"7-Scenes ({mode}) held out")
                _summary(dev + held, f"7-Scenes ({mode}) all")
                rows += dev + held
        if args.only in (None, "apartments"):
            print("generated apartments (camera 1.1-1.8 m per seed), no depth, known K:")
            dev = apartments(apt_dev, tmp, "apartments development")
            held = apartments(apt_held, tmp, "apartments held out")
            _summary(dev, "apartments development")
            _summary(held, "apartments held out")
            _summary(dev + held, "apartments all")
            rows += dev + held
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
