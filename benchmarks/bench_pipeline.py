"""Benchmark: BuildTagMap on 7-Scenes redkitchen (the 200 frames of ../shared/data).

    python benchmarks/bench_pipeline.py [--frames 200] [--sfm-frames 50] [--repeat 1] [--quick] [--keep DIR]

Prints (1) seconds per stage, total and the no-op re-run of BuildTagMap with the ground-truth
poses + depth and the default offline tagger; (2) SfM on images + depth (poses ignored, scale fitted
to depth, then a similarity fit to the ground truth to measure it) vs the given poses: seconds of
the poses stage and of the whole build, frames registered, residual scale, median camera-centre
error. ``--repeat N`` builds N times from scratch and prints medians (the no-op re-run: 5 times).
``--quick`` uses 20 frames (10 for SfM). Figures, not a timed test.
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
    result = luigi.build(
        [pipeline.BuildTagMap(scene_dir=str(scene), out_dir=str(out), tagger_threads=1, **params)],
        local_scheduler=True,
        detailed_summary=True,
        log_level="WARNING",
    )
    elapsed = time.perf_counter() - t0
    if result.status.name not in ("SUCCESS", "SUCCESS_WITH_RETRY"):
        raise SystemExit(f"BuildTagMap failed:\n{result.summary_text}")
    return elapsed


def _stage_seconds(out: Path) -> dict[str, float]:
    from tagmap.mapdir.workspace import read_build_log

    return {e["stage"]: e["seconds"] for e in read_build_log(out) if e["event"] == "done" and "seconds" in e}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--frames", type=int, default=N_AVAILABLE, help="frames for the GT-pose build (stride over the 200)"
    )
    parser.add_argument("--sfm-frames", type=int, default=50, help="frames for the SfM comparison")
    parser.add_argument("--repeat", type=int, default=1, help="builds from scratch per configuration (medians)")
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
        import numpy as np

        stride = max(1, N_AVAILABLE // frames)
        runs = []
        for _ in range(max(1, args.repeat)):
            out = root / f"gt_{frames}"
            shutil.rmtree(out, ignore_errors=True)
            total = _run(SCENE, out, stride=stride, max_frames=frames)
            runs.append((total, _stage_seconds(out)))
        noops = [_run(SCENE, out, stride=stride, max_frames=frames) for _ in range(5)]
        n = len(runs)
        print(
            f"BuildTagMap, 7-Scenes redkitchen, {frames} frames (stride {stride}), GT poses + depth, "
            f"efficientnet-lite0 + crop ensemble, 1 torch thread; median of {n} build(s)"
        )
        print(f"{'stage':<12} {'seconds':>8}")
        for stage in runs[0][1]:
            print(f"{stage:<12} {np.median([r[1][stage] for r in runs]):>8.1f}")
        print(f"{'total':<12} {np.median([r[0] for r in runs]):>8.1f}   (wall, including scheduling and publishing)")
        print(f"{'no-op rerun':<12} {np.median(noops):>8.2f}   (median of 5)")

        print(
            f"\nposes: SfM on images + depth vs given poses, {sfm_frames} frames, same build otherwise; median of {n}"
        )
        sfm_stride = max(1, N_AVAILABLE // sfm_frames)
        from tagmap.mapdir.artifacts import read_manifest

        print(f"{'poses':<12} {'poses s':>8} {'build s':>8} {'registered':>11} {'resid. scale':>12} {'median err':>10}")
        for mode in ("auto", "sfm-aligned"):
            results = []
            for _ in range(max(1, args.repeat)):
                o = root / f"poses_{mode}_{sfm_frames}"
                shutil.rmtree(o, ignore_errors=True)
                t = _run(SCENE, o, stride=sfm_stride, max_frames=sfm_frames, poses=mode)
                results.append(
                    (_stage_seconds(o).get("poses", float("nan")), t, read_manifest(o / "manifest.json")["scale"])
                )
            scale = results[len(results) // 2][2]
            label = "given" if mode == "auto" else "SfM"
            reg = f"{scale.get('n_registered')}/{scale.get('n_frames')}"
            resid = [r[2].get("alignment_residual_scale") for r in results]
            err = [r[2].get("alignment_median_centre_error_m") for r in results]
            resid_txt = f"{np.median(resid):.4f}" if resid[0] is not None else "-"
            err_txt = "%.1f cm" % (100 * np.median(err)) if err[0] is not None else "-"
            print(
                f"{label:<12} {np.median([r[0] for r in results]):>8.1f} {np.median([r[1] for r in results]):>8.1f} "
                f"{reg:>11} {resid_txt:>12} {err_txt:>10}"
            )
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
