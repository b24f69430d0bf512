"""Bad input through the real `luigi --module pipeline` CLI: one clear line naming the file and
the fix, a non-zero exit, and no partial artifact in OUT."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pipeline_helpers import run_luigi, sevenscenes_subset

from tagmap.mapdir import workspace

FINAL = ("viewpoints.parquet", "tags.parquet", "proposals.parquet", "manifest.json", "mesh.ply")


def _error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("tagmap: error: ")]


def _assert_clean_failure(proc, out: Path, must_name: str, fix_words: tuple[str, ...], kept=()) -> str:
    """One error line naming ``must_name`` and a fix; no final artifact written (``kept``: ones
    that were there before)."""
    assert proc.returncode != 0, proc.stdout + proc.stderr
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1, proc.stderr[-3000:]
    line = lines[0]
    assert must_name in line, line
    assert any(w in line for w in fix_words), line
    assert "Traceback" not in proc.stderr
    for name in FINAL:
        assert name in kept or not (out / name).exists(), name
    stages = out / "stages"
    if stages.exists():
        assert not [p for p in stages.iterdir() if p.name.startswith(".")]  # no temporary stage folders
    return line


@pytest.fixture()
def small_kitchen(sevenscenes, tmp_path) -> Path:
    return sevenscenes_subset(sevenscenes, tmp_path / "kitchen3", every=50, count=3)


def _build_args(scene: Path, out: Path, *extra: str) -> list[str]:
    return ["BuildTagMap", "--scene-dir", str(scene), "--out-dir", str(out), "--local-scheduler", *extra]


def test_empty_scene_folder(tmp_path):
    """Also run from a folder without luigi.cfg: the pipeline package falls back to its own, so the
    exit status is still non-zero."""
    scene, out = tmp_path / "empty", tmp_path / "out"
    scene.mkdir()
    proc = run_luigi(_build_args(scene, out), cwd=tmp_path)
    assert proc.returncode == 30
    _assert_clean_failure(proc, out, str(scene), ("put the images", "pass another"))


def test_missing_scene_folder(tmp_path):
    scene, out = tmp_path / "nowhere", tmp_path / "out"
    proc = run_luigi(_build_args(scene, out))
    _assert_clean_failure(proc, out, str(scene), ("--scene-dir",))


def test_truncated_image(small_kitchen, tmp_path):
    bad = sorted((small_kitchen / "frames").glob("*.color.jpg"))[1]
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    out = tmp_path / "out"
    proc = run_luigi(_build_args(small_kitchen, out))
    _assert_clean_failure(proc, out, bad.name, ("replace", "re-copy", "re-export", "remove"))


def test_depth_of_another_aspect_ratio(small_kitchen, tmp_path):
    bad = sorted((small_kitchen / "frames").glob("*.depth.png"))[0]
    depth = np.asarray(Image.open(bad))
    Image.fromarray(depth[:, :320].copy()).save(bad)  # 320x480: other aspect ratio than 640x480 RGB
    out = tmp_path / "out"
    proc = run_luigi(_build_args(small_kitchen, out))
    _assert_clean_failure(proc, out, bad.name, ("register the depth",))


def test_all_zero_depth_stops_and_skip_bad_frames_drops_it(small_kitchen, tmp_path):
    bad = sorted((small_kitchen / "frames").glob("*.depth.png"))[2]
    Image.fromarray(np.zeros((480, 640), dtype=np.uint16)).save(bad)
    out = tmp_path / "out"
    proc = run_luigi(_build_args(small_kitchen, out))
    _assert_clean_failure(proc, out, bad.name, ("--skip-bad-frames",))
    # with --skip-bad-frames the frame is dropped with its reason and ingest goes on
    out2 = tmp_path / "out2"
    proc = run_luigi(
        [
            "tagmap.Ingest",
            "--scene-dir",
            str(small_kitchen),
            "--out-dir",
            str(out2),
            "--skip-bad-frames",
            "--local-scheduler",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (ingest,) = [p for p in (out2 / "stages").iterdir() if p.name.startswith("ingest-")]
    frames = json.loads((ingest / "frames.json").read_text())
    assert len(frames["frames"]) == 2
    assert [d["path"] for d in frames["dropped"]] == [str(bad)]
    assert "all zeros" in frames["dropped"][0]["reason"]


def test_nan_pose(small_kitchen, tmp_path):
    bad = sorted((small_kitchen / "frames").glob("*.pose.txt"))[1]
    pose = np.loadtxt(bad)
    pose[0, 3] = np.nan
    np.savetxt(bad, pose)
    out = tmp_path / "out"
    proc = run_luigi(_build_args(small_kitchen, out))
    _assert_clean_failure(proc, out, bad.name, ("fix the pose", "--skip-bad-frames"))


def test_non_rigid_pose(small_kitchen, tmp_path):
    bad = sorted((small_kitchen / "frames").glob("*.pose.txt"))[0]
    pose = np.loadtxt(bad)
    pose[:3, :3] *= 1.5
    np.savetxt(bad, pose)
    out = tmp_path / "out"
    proc = run_luigi(_build_args(small_kitchen, out))
    _assert_clean_failure(proc, out, bad.name, ("fix the pose",))


def _ingest_of_scene_a(sevenscenes, tmp_path):
    """Two small scenes and an OUT where only scene a's ingest ran: (a, b, out)."""
    a = sevenscenes_subset(sevenscenes, tmp_path / "a", every=50, count=2)
    b = sevenscenes_subset(sevenscenes, tmp_path / "b", every=60, count=2)
    out = tmp_path / "out"
    proc = run_luigi(["tagmap.Ingest", "--scene-dir", str(a), "--out-dir", str(out), "--local-scheduler"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return a, b, out


def test_out_dir_of_another_scene_is_refused_once_published(sevenscenes, tmp_path):
    _, b, out = _ingest_of_scene_a(sevenscenes, tmp_path)
    (out / "manifest.json").write_text("{}")  # stands for a's published map
    record = (out / workspace.SCENE_RECORD).read_text()
    proc = run_luigi(_build_args(b, out))
    line = _assert_clean_failure(
        proc, out, str(out), ("choose another --out-dir", f"or delete {out}"), ("manifest.json",)
    )
    assert (out / "manifest.json").read_text() == "{}"  # a's map untouched
    assert "holds the published map of another scene" in line
    assert (out / workspace.SCENE_RECORD).read_text() == record  # still scene a's
    assert not (out / workspace.BUILD_STATUS).exists()  # nothing of b's written into a's folder


def test_unfinished_out_dir_of_another_scene_is_reused(sevenscenes, tmp_path):
    """The wrong folder first (only its ingest ran), then the right one into the same OUT."""
    _, b, out = _ingest_of_scene_a(sevenscenes, tmp_path)
    (old,) = (out / "stages").iterdir()
    proc = run_luigi(["tagmap.Ingest", "--scene-dir", str(b), "--out-dir", str(out), "--local-scheduler"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    (new,) = (out / "stages").iterdir()
    assert new.name != old.name and str(b.resolve()) in (out / workspace.SCENE_RECORD).read_text()


def test_out_dir_not_made_by_the_pipeline_is_refused_and_left_alone(small_kitchen, tmp_path):
    out = tmp_path / "my_documents"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    proc = run_luigi(_build_args(small_kitchen, out))
    _assert_clean_failure(proc, out, str(out), ("choose an empty or new --out-dir",))
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_unknown_tagger_is_one_clear_line(small_kitchen, tmp_path):
    out = tmp_path / "out"
    proc = run_luigi(
        [
            "tagmap.Tagging",
            "--scene-dir",
            str(small_kitchen),
            "--out-dir",
            str(out),
            "--tagger",
            "no-such-tagger",
            "--local-scheduler",
        ]
    )
    assert proc.returncode != 0
    lines = _error_lines(proc.stderr)
    assert lines and "no-such-tagger" in lines[0] and "available taggers" in lines[0]


def test_build_tag_maps_one_failed_scene_does_not_stop_the_others(tmp_path):
    from pipeline_helpers import procedural_scene

    good = procedural_scene(tmp_path / "scenes" / "flat", seed=2, n_rooms=2, n_frames=6, width=128, height=96)
    empty = tmp_path / "scenes" / "empty"
    empty.mkdir()
    scenes_file = tmp_path / "scenes.txt"
    scenes_file.write_text(f"{empty}\n# a comment\nscenes/flat\n")  # relative paths: to the file's folder
    maps = tmp_path / "maps"
    proc = run_luigi(
        [
            "BuildTagMaps",
            "--scenes-file",
            str(scenes_file),
            "--out-root",
            str(maps),
            "--local-scheduler",
            "--tagger-threads",
            "1",
        ]
    )
    assert proc.returncode != 0
    assert (maps / "flat" / "tags.parquet").exists() and (maps / "flat" / "manifest.json").exists()
    assert not (maps / "empty" / "tags.parquet").exists()
    assert "tagmap BuildTagMaps: 2 scenes, 1 built, 1 failed" in proc.stderr
    failed = [line for line in proc.stderr.splitlines() if line.strip().startswith("FAILED")]
    assert len(failed) == 1 and str(empty) in failed[0] and "scene folder is empty" in failed[0]
    assert any(line.strip().startswith("ok") and str(good) in line for line in proc.stderr.splitlines())
    # the glob form picks up both folders the same way
    proc = run_luigi(
        ["BuildTagMaps", "--scenes-glob", str(tmp_path / "scenes" / "*"), "--out-root", str(maps), "--local-scheduler"]
    )
    assert proc.returncode != 0 and "2 scenes, 1 built, 1 failed" in proc.stderr


def test_build_tag_maps_without_scenes_is_a_clear_error(tmp_path):
    proc = run_luigi(
        [
            "BuildTagMaps",
            "--scenes-file",
            str(tmp_path / "missing.txt"),
            "--out-root",
            str(tmp_path / "maps"),
            "--local-scheduler",
        ]
    )
    assert proc.returncode != 0
    assert "missing.txt: scenes file not found" in proc.stderr


def test_a_bad_option_value_is_one_line_before_any_stage_runs(small_kitchen, tmp_path):
    """Checked by the options classes: one line naming the flag and the fix, exit 30, and no stage
    runs first (a wrong --levels used to cost the whole build up to the proposals stage)."""
    for flag, value, message in (
        ("--levels", "0,2", "--levels must be < 1 (got 2)"),
        ("--sfm-matching", "fast", "--sfm-matching 'fast' is unknown; pass one of auto, sequential, exhaustive"),
        ("--crop-fractions", "0.05,abc", "--crop-fractions '0.05,abc': expected comma-separated numbers"),
    ):
        out = tmp_path / f"out{flag}"
        proc = run_luigi(_build_args(small_kitchen, out, flag, value))
        assert proc.returncode == 30, proc.stderr[-2000:]
        line = _assert_clean_failure(proc, out, flag, (message,))
        assert message in line
        assert not (out / "stages").exists()
        assert workspace.read_build_status(out)["status"] == "failed"
