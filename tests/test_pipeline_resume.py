"""SIGKILL during tagging, then a re-run: the same artifacts as an uninterrupted run, the
tagged chunks reused, and no temporary file left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

from pipeline_helpers import LUIGI, REPO, assert_frames_equal, final_artifacts, run_luigi, sevenscenes_subset
from tagmap import build

N_FRAMES = 10
BATCH = 2


def _args(scene: Path, out: Path) -> list[str]:
    # depth filter off: every frame is tagged, so there are N_FRAMES / BATCH chunk files
    return ["BuildTagMap", "--scene-dir", str(scene), "--out-dir", str(out), "--local-scheduler",
            "--batch-size", str(BATCH), "--tagger-threads", "1", "--depth-filter", "false"]


def test_sigkill_during_tagging_then_rerun_gives_identical_artifacts(sevenscenes, tmp_path):
    scene = sevenscenes_subset(sevenscenes, tmp_path / "kitchen10", every=20, count=N_FRAMES)
    reference, out = tmp_path / "reference", tmp_path / "out"
    proc = run_luigi(_args(scene, reference))
    assert proc.returncode == 0, proc.stderr[-3000:]

    killed = subprocess.Popen([LUIGI, "--module", "pipeline", *_args(scene, out)], cwd=REPO,
                              env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    chunks: list[Path] = []
    try:
        while time.monotonic() < deadline and killed.poll() is None:
            chunks = list((out / "stages").glob("tagging-*.partial/chunk-*.json")) if (out / "stages").exists() else []
            if chunks:
                break
            time.sleep(0.05)
    finally:
        os.killpg(killed.pid, signal.SIGKILL)
        killed.wait()
    assert chunks, "tagging never started before the deadline"
    # the kill really interrupted tagging: no finished tagging folder, some batches still to do
    assert not [p for p in (out / "stages").glob("tagging-*") if build.stage_complete(p)]
    partial = chunks[0].parent
    n_done = len(list(partial.glob("chunk-*.json")))
    assert 1 <= n_done < N_FRAMES // BATCH
    assert not (out / "viewpoints.parquet").exists()

    proc = run_luigi(_args(scene, out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = final_artifacts(reference), final_artifacts(out)
    for name in a:
        assert_frames_equal(a[name], b[name])
    notes = [e for e in build.read_build_log(out) if e["stage"] == "tagging" and e["event"] == "note"]
    assert notes[-1]["reused"] == n_done and notes[-1]["tagged"] == N_FRAMES // BATCH - notes[-1]["reused"]
    assert build.leftover_temporaries(out) == []
    assert not partial.exists()
    # and a third run does nothing
    proc = run_luigi(_args(scene, out))
    assert proc.returncode == 0 and "Did not run any tasks" in proc.stderr + proc.stdout
