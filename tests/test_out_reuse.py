"""A failed build never blocks the next (issue 22 item 4), and one predicate decides "only this
pipeline's own files" for OUT reuse and `tagmap clean` (issue 20 item 8)."""

from __future__ import annotations

import json

import pytest

from tagmap.cli import main
from tagmap.errors import InputError
from tagmap.mapdir import hashing, workspace

HASH_A = "0123456789ab"
HASH_B = "ba9876543210"


def _scene(path, text):
    path.mkdir(parents=True)
    (path / "img.txt").write_text(text)
    return path


def _failed_out(out, scene, stages=("ingest", "poses")):
    """What a build of ``scene`` that failed leaves: its record, stage folders, log and status."""
    workspace.claim_out_dir(out, scene, hashing.fingerprint_inputs(scene))
    for i, stage in enumerate(stages):
        d = out / "stages" / f"{stage}-{(HASH_A, HASH_B)[i % 2]}"
        d.mkdir(parents=True)
        (d / "stage.json").write_text("{}")
        (d / "data.bin").write_bytes(b"x" * 10)
    (out / "stages" / f"mesh-{HASH_A}.partial").mkdir()
    workspace.append_build_log(out, "ingest", HASH_A, "start")
    workspace.write_build_status(out, "failed", None, "InputError: something", str(scene))
    return out


def test_failed_out_of_another_scene_is_reused_its_stage_folders_removed(tmp_path):
    a, b = _scene(tmp_path / "a", "A"), _scene(tmp_path / "b", "B")
    out = _failed_out(tmp_path / "out", a)
    log_before = (out / workspace.BUILD_LOG).read_text()
    workspace.prepare_out_dir(out, b)
    record = json.loads((out / workspace.SCENE_RECORD).read_text())
    assert record["scene_dir"] == str(b.resolve())
    assert list((out / "stages").iterdir()) == []  # a's stage folders (and partial work) are gone
    log = (out / workspace.BUILD_LOG).read_text()
    assert log.startswith(log_before) and "reused the out directory" in log and "3 stage folders removed" in log


def test_published_map_of_another_scene_is_refused_naming_the_way_out(tmp_path):
    a, b = _scene(tmp_path / "a", "A"), _scene(tmp_path / "b", "B")
    out = _failed_out(tmp_path / "out", a)
    (out / "manifest.json").write_text("{}")
    with pytest.raises(InputError) as e:
        workspace.prepare_out_dir(out, b)
    msg = str(e.value)
    assert "holds the published map of another scene" in msg and str(a.resolve()) in msg
    assert "choose another --out-dir" in msg and f"delete {out.resolve()}" in msg and "\n" not in msg
    assert len(list((out / "stages").iterdir())) == 3  # nothing removed


@pytest.mark.parametrize("foreign", ["notes.txt", "stages/my-results", "cache/user.bin", "transcripts"])
def test_a_file_the_pipeline_did_not_make_blocks_reuse(tmp_path, foreign):
    a, b = _scene(tmp_path / "a", "A"), _scene(tmp_path / "b", "B")
    out = _failed_out(tmp_path / "out", a)
    path = out / foreign
    path.parent.mkdir(parents=True, exist_ok=True)
    path.mkdir() if "." not in path.name else path.write_text("mine")
    assert workspace.foreign_entries(out) == [path]
    with pytest.raises(InputError, match=r"not made by this pipeline \(.+ is not its\)"):
        workspace.prepare_out_dir(out, b)
    assert path.exists() and len([p for p in (out / "stages").iterdir() if p.name != "my-results"]) == 3


def test_only_pipeline_files_predicate(tmp_path):
    out = tmp_path / "out"
    assert not workspace.foreign_entries(out)  # nothing there
    a = _scene(tmp_path / "a", "A")
    _failed_out(out, a)
    (out / "cache").mkdir()
    (out / "cache" / "tag_embeddings-minilm-abc.npy").write_bytes(b"")
    (out / "viewpoints.parquet").write_bytes(b"")
    assert not workspace.foreign_entries(out)
    (out / "stages" / "ingest-short").mkdir()  # not a stage folder's name
    assert workspace.foreign_entries(out) == [out / "stages" / "ingest-short"]


def test_clean_caches_removes_only_tagmaps_caches(tmp_path, capsys):
    a = _scene(tmp_path / "a", "A")
    out = _failed_out(tmp_path / "out", a)
    cache = out / "cache"
    cache.mkdir()
    (cache / "tag_embeddings-minilm-abc.npy").write_bytes(b"\x93NUMPY")
    (cache / "my-notes.txt").write_text("precious")
    assert main(["clean", str(out), "--caches"]) == 0
    assert sorted(p.name for p in cache.iterdir()) == ["my-notes.txt"]
    (cache / "my-notes.txt").unlink()
    (cache / "tag_embeddings-minilm-def.npy").write_bytes(b"")
    assert main(["clean", str(out), "--caches"]) == 0
    assert not cache.exists()  # only tagmap's files were in it


def test_clean_refuses_a_folder_that_only_has_a_stages_folder(tmp_path, capsys):
    d = tmp_path / "project"
    (d / "stages" / "chapter-1").mkdir(parents=True)
    (d / "cache").mkdir()
    (d / "cache" / "thumbnails.db").write_text("user data")
    assert main(["clean", str(d), "--caches"]) == 2
    assert "not a map directory of the pipeline" in capsys.readouterr().err
    assert (d / "cache" / "thumbnails.db").exists() and (d / "stages" / "chapter-1").is_dir()


@pytest.mark.parametrize("inside", ["out", "frames/out"])
def test_out_dir_inside_the_scene_folder_builds_and_reruns_add_no_stage_folders(sevenscenes, tmp_path, inside):
    """Issue 22 item 5 (reported: Ingest done, then Poses 'Unfulfilled dependency at run time', stage
    folders piling up on re-runs). OUT inside the scene folder, also inside its frames/ folder."""
    from pipeline_helpers import run_luigi, sevenscenes_subset

    scene = sevenscenes_subset(sevenscenes, tmp_path / "scene", every=40, count=3)
    out = scene / inside
    args = [
        "BuildTagMap",
        "--scene-dir",
        str(scene),
        "--out-dir",
        str(out),
        "--mesh-voxel-m",
        "0.05",
        "--local-scheduler",
    ]
    first = run_luigi(args)
    assert first.returncode == 0 and "Unfulfilled dependency" not in first.stderr, first.stderr[-3000:]
    stages = sorted(p.name for p in (out / "stages").iterdir())
    again = run_luigi(args)
    assert again.returncode == 0 and "Unfulfilled dependency" not in again.stderr, again.stderr[-3000:]
    assert sorted(p.name for p in (out / "stages").iterdir()) == stages
    assert (out / "manifest.json").is_file()
