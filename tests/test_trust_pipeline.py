"""Issue 10 (trust) through the Luigi CLI: a second build of a running OUT fails naming it (item 4),
and an OUT inside the scene folder, with relative paths, builds once and then reuses (item 7)."""

from __future__ import annotations

import socket
import subprocess

import pytest
from pipeline_helpers import procedural_scene, run_luigi, stages_run

from tagmap.mapdir import buildlock, workspace
from tagmap.stages import STAGES


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return procedural_scene(tmp_path_factory.mktemp("trust-luigi") / "flat", seed=5, n_rooms=1, n_frames=6)


def test_second_build_of_a_running_out_fails_naming_pid_and_host(scene, tmp_path):
    out = tmp_path / "out"
    sleeper = subprocess.Popen(["sleep", "120"])
    try:  # a build of another process is running into OUT (its registration in build.lock)
        buildlock.acquire(out, "0123456789ab", buildlock.Owner.this_process(pid=sleeper.pid))
        proc = run_luigi(["BuildTagMap", "--scene-dir", str(scene), "--out-dir", str(out), "--local-scheduler"])
        assert proc.returncode != 0, proc.stderr[-2000:]
        assert f"pid {sleeper.pid}@{socket.gethostname()}" in proc.stderr
        assert "Traceback" not in proc.stderr
        assert not (out / "stages").exists() and workspace.read_build_status(out) is None
    finally:
        sleeper.kill()
        sleeper.wait()


def test_out_dir_inside_the_scene_dir_with_relative_paths(scene, tmp_path):
    import shutil

    local = tmp_path / "photos"
    shutil.copytree(scene, local)
    args = ["BuildTagMap", "--scene-dir", ".", "--out-dir", "out", "--local-scheduler"]
    first = run_luigi(args, cwd=local)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "Traceback" not in first.stderr
    out = local / "out"
    folders = sorted(p.name for p in (out / "stages").iterdir())
    assert len(folders) == len(STAGES)
    second = run_luigi(args, cwd=local)
    assert second.returncode == 0, second.stderr[-3000:]
    assert sorted(p.name for p in (out / "stages").iterdir()) == folders  # no stage folder per run
    assert len(stages_run(out)) == len(STAGES)  # nothing ran again


def test_out_dir_that_is_a_file_is_one_line(scene, tmp_path):
    out = tmp_path / "out"
    out.write_text("not a folder")
    proc = run_luigi(["BuildTagMap", "--scene-dir", str(scene), "--out-dir", str(out), "--local-scheduler"])
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("tagmap: error:")]
    assert len(errors) == 1 and f"{out}: is a file, not a folder" in errors[0], proc.stderr[-2000:]
    assert out.read_text() == "not a folder"
