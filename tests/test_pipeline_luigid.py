"""Scale-out on Luigi itself: a central scheduler (luigid) on 127.0.0.1 and two worker processes
over three small scenes; every scene is built exactly once, then the scheduler is stopped."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from pipeline_helpers import LUIGI, REPO, procedural_scene

from tagmap import stages
from tagmap.mapdir import workspace

LUIGID = str(Path(sys.executable).with_name("luigid"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"luigid did not listen on port {port}")


@pytest.fixture()
def three_scenes(tmp_path) -> list[Path]:
    first = procedural_scene(tmp_path / "scenes" / "flat_a", seed=5, n_rooms=2, n_frames=8, width=128, height=96)
    scenes = [first]
    for name in ("flat_b", "flat_c"):  # copies of our own generated scene (distinct folders)
        scenes.append(Path(shutil.copytree(first, tmp_path / "scenes" / name)))
    return scenes


def test_luigid_two_workers_build_each_scene_once(three_scenes, tmp_path):
    port = _free_port()
    scenes_file = tmp_path / "scenes.txt"
    scenes_file.write_text("# three small scenes\n" + "\n".join(str(s) for s in three_scenes) + "\n")
    maps = tmp_path / "maps"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    scheduler = subprocess.Popen(
        [LUIGID, "--port", str(port), "--address", "127.0.0.1", "--state-path", str(tmp_path / "luigid-state.pickle")],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_for_port(port)
        cmd = [
            LUIGI,
            "--module",
            "pipeline",
            "BuildTagMaps",
            "--scenes-file",
            str(scenes_file),
            "--out-root",
            str(maps),
            "--scheduler-host",
            "127.0.0.1",
            "--scheduler-port",
            str(port),
            "--tagger-threads",
            "1",
            "--worker-keep-alive",
            "--no-lock",
        ]  # two workers, one machine
        workers = [
            subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)
        ]
        outputs = [w.communicate(timeout=600) for w in workers]
        codes = [w.returncode for w in workers]
    finally:
        scheduler.send_signal(signal.SIGTERM)
        try:
            scheduler.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(scheduler.pid, signal.SIGKILL)
            scheduler.wait()
    assert scheduler.returncode is not None
    assert codes == [0, 0], [o[1][-3000:] for o in outputs]
    pids = set()
    for scene in three_scenes:
        out = maps / scene.name
        log = workspace.read_build_log(out)
        starts = Counter(e["stage"] for e in log if e["event"] == "start")
        assert starts == Counter({s: 1 for s in stages.STAGES}), (scene.name, starts)
        assert sum(e["event"] == "published" for e in log) == 1
        assert (out / "tags.parquet").exists() and (out / "proposals.parquet").exists()
        assert workspace.read_build_status(out)["status"] == "ok"
        pids |= {e["pid"] for e in log}
    assert len(pids) >= 2  # both worker processes did some of the work
    summaries = [o[1] for o in outputs]
    assert all("3 scenes, 3 built, 0 failed" in s for s in summaries), summaries
