"""Benchmark: BuildTagMap on 7-Scenes redkitchen (the 200 frames of ../shared/data).

    python benchmarks/bench_pipeline.py [--frames 200] [--sfm-frames 50] [--quick] [--keep DIR]

Prints (1) seconds per stage, total and the no-op re-run of BuildTagMap with the ground-truth
poses + depth and the default offline tagger; (2) SfM on images + depth (poses ignored, scale fitted
to depth, then a similarity fit to the ground truth to measure it) vs the given poses: seconds of
the poses stage and of the whole build, frames registered, residual scale, median camera-centre
error. ``--quick`` uses 20 frames (10 for SfM). Figures, not a timed test.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
SCENE = SHARED / "7scenes_redkitchen_tsdf_subset"
N_AVAILABLE = 200


def _run(scene: Path, out: Path, **params) -> float:
    import luigi

    import pipeline

    t0 = time.perf_counter()
    result = luigi.build([pipeline.BuildTagMap(scene_dir=str(scene), out_dir=str(out), tagger_threads=1, **params)],
                         local_scheduler=True, detailed_summary=True, log_level="WARNING")
    elapsed = time.perf_counter() - t0
    if result.status.name not in ("SUCCESS", "SUCCESS_WITH_RETRY"):
        raise SystemExit(f"BuildTagMap failed:\n{result.summary_text}")
    return elapsed


def _stage_seconds(out: Path) -> dict[str, float]:
    from tagmap.build import read_build_log

    return {e["stage"]: e["seconds"] for e in read_build_log(out) if e["event"] == "done" and "seconds" in e}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=N_AVAILABLE, help="frames for the GT-pose build (stride over the 200)")
    parser.add_argument("--sfm-frames", type=int, default=50, help="frames for the SfM comparison")
    parser.add_argument("--quick", action="store_true", help="20 frames, 10 for SfM")
    parser.add_argument("--keep", default=None, help="keep the map directories in this folder")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    frames, sfm_frames = (20, 10) if args.quick else (args.frames, args.sfm_frames)
    if not SCENE.is_dir():
        print(f"skipped: {SCENE} not found")
        return 0
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        stride = max(1, N_AVAILABLE // frames)
        out = root / f"gt_{frames}"
        shutil.rmtree(out, ignore_errors=True)
        total = _run(SCENE, out, stride=stride, max_frames=frames)
        stages = _stage_seconds(out)
        noop = _run(SCENE, out, stride=stride, max_frames=frames)
        print(f"BuildTagMap, 7-Scenes redkitchen, {frames} frames (stride {stride}), GT poses + depth, "
              f"efficientnet-lite0 + crop ensemble, 1 torch thread")
        print(f"{'stage':<12} {'seconds':>8}")
        for stage, sec in stages.items():
            print(f"{stage:<12} {sec:>8.1f}")
        print(f"{'total':<12} {total:>8.1f}   (wall, including scheduling and publishing)")
        print(f"{'no-op rerun':<12} {noop:>8.2f}")

        print(f"\nposes: SfM on images + depth vs given poses, {sfm_frames} frames, same build otherwise")
        sfm_stride = max(1, N_AVAILABLE // sfm_frames)
        rows = []
        for mode in ("auto", "sfm-aligned"):
            o = root / f"poses_{mode}_{sfm_frames}"
            shutil.rmtree(o, ignore_errors=True)
            t = _run(SCENE, o, stride=sfm_stride, max_frames=sfm_frames, poses=mode)
            from tagmap.artifacts import read_manifest

            scale = read_manifest(o / "manifest.json")["scale"]
            rows.append((mode, _stage_seconds(o).get("poses", float("nan")), t, scale))
        print(f"{'poses':<12} {'poses s':>8} {'build s':>8} {'registered':>11} {'resid. scale':>12} {'median err':>10}")
        for mode, sec, t, scale in rows:
            label = "given" if mode == "auto" else "SfM"
            reg = f"{scale.get('n_registered')}/{scale.get('n_frames')}"
            resid = scale.get("alignment_residual_scale")
            err = scale.get("alignment_median_centre_error_m")
            print(f"{label:<12} {sec:>8.1f} {t:>8.1f} {reg:>11} {('%.4f' % resid) if resid else '-':>12} "
                  f"{('%.1f cm' % (100 * err)) if err is not None else '-':>10}")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
