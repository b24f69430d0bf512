"""The plain-Python driver builds the same stage folders (same hashes) and the same artifacts as
the Luigi pipeline, reuses finished stages and publishes like it."""

from __future__ import annotations

import json

import luigi
import pytest
from pipeline_helpers import assert_frames_equal, final_artifacts, procedural_scene, stages_run

import pipeline
from tagmap.driver import build_map
from tagmap.errors import InputError
from tagmap.mapdir import workspace
from tagmap.stages import STAGES
from tagmap.stages.options import BuildOptions


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return procedural_scene(tmp_path_factory.mktemp("driver") / "flat", seed=4, n_rooms=2, n_frames=8)


def _stage_folders(out):
    return sorted(p.name for p in (out / "stages").iterdir() if not p.name.startswith("."))


def test_driver_and_luigi_build_the_same_map(scene, tmp_path):
    by_driver, by_luigi = tmp_path / "driver", tmp_path / "luigi"
    options = BuildOptions.from_flat(min_depth_m=0.5, tagger_threads=1)
    assert build_map(scene, by_driver, options) == by_driver
    task = pipeline.BuildTagMap(scene_dir=str(scene), out_dir=str(by_luigi), min_depth_m=0.5, tagger_threads=1)
    result = luigi.build([task], local_scheduler=True, detailed_summary=True, log_level="WARNING")
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    assert _stage_folders(by_driver) == _stage_folders(by_luigi)
    assert {f"{s}-{h}" for s, h in task.stage_hashes.items()} == set(_stage_folders(by_driver))
    a, b = final_artifacts(by_driver), final_artifacts(by_luigi)
    for name in a:
        assert_frames_equal(a[name], b[name])
    ma = json.loads((by_driver / "manifest.json").read_text())
    mb = json.loads((by_luigi / "manifest.json").read_text())
    assert ma["parameters"] == mb["parameters"] == options.to_dict() and ma["stages"] == mb["stages"]
    assert workspace.read_build_status(by_driver)["run_hash"] == workspace.read_build_status(by_luigi)["run_hash"]
    # the driver on the map Luigi built: already published, nothing runs
    n = len(stages_run(by_luigi))
    build_map(scene, by_luigi, options)
    assert len(stages_run(by_luigi)) == n
    assert workspace.leftover_temporaries(by_driver) == []


def test_driver_reruns_only_the_affected_stages(scene, tmp_path):
    out = tmp_path / "out"
    build_map(scene, out, BuildOptions.from_flat(tagger_threads=1))
    assert sorted(stages_run(out)) == sorted(STAGES)
    build_map(scene, out, BuildOptions.from_flat(tagger_threads=1, graph_radius_m=3.0))
    assert stages_run(out)[len(STAGES) :] == ["pose_graph"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["parameters"]["pose_graph"] == {"graph_radius_m": 3.0}


def test_driver_failure_is_one_error_and_a_failed_status(scene, tmp_path):
    import shutil

    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    with pytest.raises(InputError, match="scene folder is empty"):
        build_map(empty, out)
    status = workspace.read_build_status(out)
    assert status["status"] == "failed" and "scene folder is empty" in status["message"]
    assert not (out / "tags.parquet").exists()
    # the user fills the folder and builds again into the same OUT: it is still this scene's
    # (it holds only the pipeline's bookkeeping), not "a folder not made by this pipeline"
    empty.rmdir()
    shutil.copytree(scene, empty)
    build_map(empty, out, BuildOptions.from_flat(tagger_threads=1))
    assert workspace.read_build_status(out)["status"] == "ok" and (out / "tags.parquet").exists()
