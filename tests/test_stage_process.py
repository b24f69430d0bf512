"""Heavy stages run in child processes (issue 18 part 4): the driver stays small, torch, open3d
and pycolmap never share one process (the driver holds at most open3d: mesh, raycasts), errors and
notes come back as before, the build log records each stage's peak memory, and a child dies with
its driver."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pipeline_helpers import REPO, procedural_scene, sevenscenes_subset

from tagmap.errors import TagmapError
from tagmap.mapdir import workspace


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    return procedural_scene(tmp_path_factory.mktemp("proc") / "flat", seed=5, n_rooms=1, n_frames=6)


_DRIVER = r"""
import json, sys
from tagmap.driver import build_map
from tagmap.stages.options import BuildOptions
build_map(sys.argv[1], sys.argv[2], BuildOptions.from_flat(tagger="efficientnet-lite0", tagger_threads=1))
heavy = [m for m in ("torch", "pycolmap") if m in sys.modules]
print(json.dumps({"heavy": heavy}))
"""


def _done(out: Path) -> dict[str, dict]:
    return {e["stage"]: e for e in workspace.read_build_log(out) if e["event"] == "done"}


def test_heavy_stages_run_in_children_and_the_driver_stays_small(flat, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("TAGMAP_STAGE_PROCESSES", None)
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER, str(flat), str(out)], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the driver itself never imported torch (tagging) or pycolmap (it holds open3d: mesh, raycasts)
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"heavy": []}
    done = _done(out)
    assert {s for s, e in done.items() if e["process"] == "child"} == {"tagging"}
    for e in done.values():  # every stage's peak memory, and the driver's beside it
        assert e["peak_rss_mb"] > 10 and 10 < e["driver_rss_mb"] < 600
    assert done["tagging"]["peak_rss_mb"] > done["keyframes"]["peak_rss_mb"]  # torch lived in its child only
    notes = {e.get("message") for e in workspace.read_build_log(out) if e["event"] == "note"}
    assert "tagged 1 batches, reused 0 from chunk files" in notes  # a child's note, logged by the driver
    assert workspace.leftover_temporaries(out) == []


def test_inline_mode_builds_the_same_folders(flat, tmp_path, monkeypatch):
    from tagmap.driver import build_map
    from tagmap.stages.options import BuildOptions

    options = BuildOptions.from_flat(tagger_threads=1)
    build_map(flat, tmp_path / "a", options)
    monkeypatch.setenv("TAGMAP_STAGE_PROCESSES", "inline")
    build_map(flat, tmp_path / "b", options)
    assert {e["process"] for e in _done(tmp_path / "b").values()} == {"inline"}
    assert "child" in {e["process"] for e in _done(tmp_path / "a").values()}
    names = sorted(p.name for p in (tmp_path / "a" / "stages").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b" / "stages").iterdir())
    for name in ("viewpoints.parquet", "tags.parquet", "proposals.parquet"):
        assert (tmp_path / "a" / name).read_bytes() != b""
    monkeypatch.setenv("TAGMAP_STAGE_PROCESSES", "sideways")
    with pytest.raises(TagmapError, match="TAGMAP_STAGE_PROCESSES='sideways': unknown"):
        build_map(flat, tmp_path / "c", options)


def test_an_error_in_a_child_stage_is_the_same_one_line(sevenscenes, tmp_path):
    """The tagging stage (a child) refuses the labels tagger on 7-Scenes: the driver raises the
    same InputError, records it in build-status.json, and leaves no stage folder or temporary."""
    from tagmap.driver import build_map
    from tagmap.errors import InputError
    from tagmap.stages.options import BuildOptions

    scene = sevenscenes_subset(sevenscenes, tmp_path / "k3", every=20, count=3)
    out = tmp_path / "out"
    with pytest.raises(InputError, match=r"--tagger labels needs labels/ images .*; pass another --tagger"):
        build_map(scene, out, BuildOptions.from_flat(tagger="labels", tagger_threads=1))
    status = workspace.read_build_status(out)
    assert status["status"] == "failed" and "needs labels/ images" in status["message"]
    done = _done(out)
    assert done["mesh"]["process"] == "inline" and "tagging" not in done
    assert not list((out / "stages").glob("tagging-*")) and workspace.leftover_temporaries(out) == []


def test_a_bug_in_a_child_keeps_its_traceback():
    from tagmap.stages.process import _child_error

    exc = _child_error("mesh", {"error": "", "text": "boom", "traceback": "Traceback ...\nZeroDivisionError: boom"})
    assert isinstance(exc, RuntimeError) and "ZeroDivisionError: boom" in str(exc)
    assert isinstance(_child_error("mesh", {"error": "", "tagmap_error": True, "text": "x.png: bad"}), TagmapError)


def _children(pid: int) -> list[int]:
    kids = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
        except OSError:
            continue
        if int(fields.get("PPid", "0").strip()) == pid:
            kids.append(int(status.parent.name))
    return kids


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="Linux only")
def test_a_child_stage_dies_with_its_driver(flat, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    driver = subprocess.Popen(
        [sys.executable, "-c", _DRIVER, str(flat), str(out)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline, kids = time.monotonic() + 300, []
        while time.monotonic() < deadline and driver.poll() is None and not kids:
            kids = _children(driver.pid)
            time.sleep(0.05)
        assert kids, "no stage ever ran in a child process"
        driver.send_signal(signal.SIGKILL)  # the driver alone, not its process group
        driver.wait()
        deadline = time.monotonic() + 30

        def alive() -> list[int]:  # not ours to reap: gone, or a zombie waiting for init
            return [k for k in kids if Path(f"/proc/{k}/status").exists() and "zombie" not in _state(k)]

        while time.monotonic() < deadline and alive():
            time.sleep(0.1)
        assert alive() == []
    finally:
        if driver.poll() is None:
            driver.kill()


def _state(pid: int) -> str:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("State:"):
                return line
    except OSError:
        return "gone"
    return ""


def test_tagging_runs_forward_passes_of_one_frame_on_a_cpu():
    from tagmap.stages.tagging import CPU_PASS_IMAGES, forward_pass_kwargs

    assert CPU_PASS_IMAGES == 1
    assert forward_pass_kwargs({"batch_size": 8, "device": "cpu"}) == {"batch_size": 1, "device": "cpu"}
    assert forward_pass_kwargs({"batch_size": 8, "device": "cuda:0"})["batch_size"] == 8
    assert forward_pass_kwargs({"instances": "x.json"}) == {"instances": "x.json"}  # the labels tagger


def test_a_prewarmed_child_is_taken_once_and_an_unused_one_is_killed():
    from tagmap.stages import process

    process.prewarm("tagging")
    child = process._WARM["tagging"]
    try:
        process.prewarm("tagging")
        assert process._WARM["tagging"] is child and child.proc.poll() is None  # idempotent, alive
        assert process._take("tagging") is child and "tagging" not in process._WARM
    finally:
        child.proc.kill()
        child.proc.wait()
        os.close(child.read_fd)
    process.prewarm("tagging")
    again = process._WARM["tagging"]
    process.discard_prewarmed()
    assert again.proc.poll() is not None and process._WARM == {}
