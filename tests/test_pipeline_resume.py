"""SIGKILL during tagging, then a re-run: the same artifacts as an uninterrupted run, the
tagged chunks reused, and no temporary file left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from pipeline_helpers import LUIGI, REPO, assert_frames_equal, final_artifacts, run_luigi, sevenscenes_subset

from tagmap.mapdir import workspace

N_FRAMES = 10
BATCH = 2


def _args(scene: Path, out: Path) -> list[str]:
    # depth filter off: every frame is tagged, so there are N_FRAMES / BATCH chunk files
    return [
        "BuildTagMap",
        "--scene-dir",
        str(scene),
        "--out-dir",
        str(out),
        "--local-scheduler",
        "--batch-size",
        str(BATCH),
        "--tagger-threads",
        "1",
        "--depth-filter",
        "false",
    ]


@pytest.fixture(scope="module")
def scene_and_reference(sevenscenes, tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("resume")
    scene = sevenscenes_subset(sevenscenes, root / "kitchen10", every=20, count=N_FRAMES)
    reference = root / "reference"
    proc = run_luigi(_args(scene, reference))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return scene, reference


def _run_and_kill_when(scene: Path, out: Path, pattern: str, timeout: float = 300) -> list[Path]:
    """Start the build in its own process group and SIGKILL the group once ``pattern`` matches
    under OUT/stages (polled every 20 ms). Returns the matches seen."""
    killed = subprocess.Popen(
        [LUIGI, "--module", "pipeline", *_args(scene, out)],
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + timeout
    found: list[Path] = []
    try:
        while time.monotonic() < deadline and killed.poll() is None:
            found = list((out / "stages").glob(pattern)) if (out / "stages").exists() else []
            if found:
                break
            time.sleep(0.02)
    finally:
        os.killpg(killed.pid, signal.SIGKILL)
        killed.wait()
    return found


def test_sigkill_during_tagging_then_rerun_gives_identical_artifacts(scene_and_reference, tmp_path):
    scene, reference = scene_and_reference
    out = tmp_path / "out"
    chunks = _run_and_kill_when(scene, out, "tagging-*.partial/chunk-*.json")
    assert chunks, "tagging never started before the deadline"
    # the kill really interrupted tagging: no finished tagging folder, some batches still to do
    assert not [p for p in (out / "stages").glob("tagging-*") if workspace.stage_complete(p)]
    partial = chunks[0].parent
    n_done = len(list(partial.glob("chunk-*.json")))
    assert 1 <= n_done < N_FRAMES // BATCH
    assert not (out / "viewpoints.parquet").exists()

    proc = run_luigi(_args(scene, out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = final_artifacts(reference), final_artifacts(out)
    for name in a:
        assert_frames_equal(a[name], b[name])
    notes = [e for e in workspace.read_build_log(out) if e["stage"] == "tagging" and e["event"] == "note"]
    assert notes[-1]["reused"] == n_done and notes[-1]["tagged"] == N_FRAMES // BATCH - notes[-1]["reused"]
    assert workspace.leftover_temporaries(out) == []
    assert not partial.exists()
    # and a third run does nothing
    proc = run_luigi(_args(scene, out))
    assert proc.returncode == 0 and "Did not run any tasks" in proc.stderr + proc.stdout


def test_sigkill_inside_a_stage_leaves_no_half_folder_and_rerun_is_identical(scene_and_reference, tmp_path):
    """Killed while the mesh stage writes its temporary folder: nothing half-written is taken for
    a result; the re-run redoes that stage, removes the dead run's folder, and matches."""
    scene, reference = scene_and_reference
    out = tmp_path / "out"
    temporaries = _run_and_kill_when(scene, out, ".mesh-*.tmp-*")
    assert temporaries, "the mesh stage never started before the deadline"
    assert not [p for p in (out / "stages").glob("mesh-*") if workspace.stage_complete(p)]
    proc = run_luigi(_args(scene, out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = final_artifacts(reference), final_artifacts(out)
    for name in a:
        assert_frames_equal(a[name], b[name])
    assert workspace.leftover_temporaries(out) == []
