"""The Luigi pipeline: stage hashing, stage folders, chunked tagging, and real end-to-end runs.

End-to-end runs use 7-Scenes with ground-truth poses + depth (20 frames, every 10th of the 200)
and the project's procedural apartment with the labels tagger.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import luigi
import numpy as np
import pytest
from pipeline_helpers import final_artifacts, procedural_scene, sevenscenes_subset, stages_run

import pipeline
from tagmap import stages
from tagmap.errors import InputError
from tagmap.mapdir import hashing, workspace
from tagmap.sfm import similarity_align
from tagmap.stages import poses as poses_stage
from tagmap.stages import tagging
from tagmap.stages.options import TaggingOptions

DOWNSTREAM_OF_DEPTH = ["depth", "tagging", "export", "pose_graph", "proposals"]


def _build(task: luigi.Task, workers: int = 1) -> luigi.execution_summary.LuigiRunResult:
    return luigi.build([task], local_scheduler=True, detailed_summary=True, workers=workers, log_level="WARNING")


# --- constructed cases ------------------------------------------------------------------------
def test_config_hash_depends_on_params_and_upstream():
    a = hashing.config_hash("depth", {"min_depth_m": 0.6}, {"mesh": "x"})
    assert a == hashing.config_hash("depth", {"min_depth_m": 0.6}, {"mesh": "x"})
    assert a != hashing.config_hash("depth", {"min_depth_m": 0.7}, {"mesh": "x"})
    assert a != hashing.config_hash("depth", {"min_depth_m": 0.6}, {"mesh": "y"})
    assert a != hashing.config_hash("tagging", {"min_depth_m": 0.6}, {"mesh": "x"})
    assert len(a) == hashing.HASH_LENGTH


def test_changed_parameter_changes_exactly_the_affected_stage_hashes(tmp_path):
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "a.txt").write_text("x")
    base = pipeline.BuildTagMap(scene_dir=str(scene), out_dir=str(tmp_path / "out"))
    h0 = base.stage_hashes

    def changed(**kw):
        h = pipeline.BuildTagMap(scene_dir=str(scene), out_dir=str(tmp_path / "out"), **kw).stage_hashes
        return sorted(s for s in h if h[s] != h0[s])

    assert changed(min_depth_m=0.8) == sorted(DOWNSTREAM_OF_DEPTH)
    assert changed(crop_ensemble=False) == sorted(["tagging", "export", "proposals"])
    assert changed(graph_radius_m=3.0) == ["pose_graph"]
    assert changed(dbscan_eps_m=0.5) == ["proposals"]
    assert changed(far_cap_m=5.0) == sorted(DOWNSTREAM_OF_DEPTH)  # far planes and the localization cap
    assert changed(stride=2) == sorted(stages.STAGES)
    (scene / "a.txt").write_text("y")  # an edited input re-ingests everything
    assert sorted(
        s
        for s, h in pipeline.BuildTagMap(scene_dir=str(scene), out_dir=str(tmp_path / "out")).stage_hashes.items()
        if h != h0[s]
    ) == sorted(stages.STAGES)


def test_building_stage_dir_is_all_or_nothing(tmp_path):
    final = tmp_path / "stages" / "mesh-abc"
    with pytest.raises(RuntimeError), workspace.building_stage_dir(final) as tmp:
        (tmp / "mesh.ply").write_text("half")
        raise RuntimeError("killed")
    assert not final.exists() and not list((tmp_path / "stages").iterdir())
    with workspace.building_stage_dir(final, {"stage": "mesh"}) as tmp:
        (tmp / "mesh.ply").write_text("whole")
    assert workspace.stage_complete(final) and (final / "mesh.ply").read_text() == "whole"


def test_claim_out_dir_refuses_another_scene(tmp_path):
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "out"
    for d, text in ((a, "A"), (b, "B")):
        d.mkdir()
        (d / "img.txt").write_text(text)
    workspace.claim_out_dir(out, a, hashing.fingerprint_inputs(a))
    workspace.claim_out_dir(out, a, hashing.fingerprint_inputs(a))  # same scene: fine
    (out / "manifest.json").write_text("{}")  # a published map of a (an unpublished one is reused)
    with pytest.raises(InputError, match="holds the published map of another scene"):
        workspace.claim_out_dir(out, b, hashing.fingerprint_inputs(b))
    moved = tmp_path / "a_moved"
    a.rename(moved)  # same contents elsewhere: same scene
    workspace.claim_out_dir(out, moved, hashing.fingerprint_inputs(moved))
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not made by this pipeline"):
        workspace.claim_out_dir(stranger, a.parent / "a_moved", hashing.fingerprint_inputs(moved))


def test_tag_in_chunks_resumes_only_missing_batches(tmp_path):
    items = [tagging.TagItem(f"v{i}", f"img{i}") for i in range(7)]
    calls: list[list[str]] = []

    def tag_batch(inputs):
        calls.append([it.viewpoint_id for it in inputs])
        return [[(f"tag{int(it.viewpoint_id[1:]) % 3}", 0.5 + 0.01 * int(it.viewpoint_id[1:]))] for it in inputs]

    full = tagging.tag_in_chunks(items, tag_batch, lambda it: it, tmp_path / "a", batch_size=3)
    assert calls == [["v0", "v1", "v2"], ["v3", "v4", "v5"], ["v6"]]
    assert full[4] == ("tag1", "v4", pytest.approx(0.54))
    # a killed run left chunk 0 and chunk 2: only batch 1 is tagged again, same rows
    part = tmp_path / "b"
    part.mkdir()
    for k in (0, 2):
        (part / tagging.chunk_name(k)).write_text((tmp_path / "a" / tagging.chunk_name(k)).read_text())
    (part / ".chunk-00001.json.x.tmp").write_text("half-written")
    calls.clear()
    resumed = tagging.tag_in_chunks(items, tag_batch, lambda it: it, part, batch_size=3)
    assert calls == [["v3", "v4", "v5"]]
    assert resumed == full
    assert not list(part.glob(".*tmp*"))
    # a chunk for other frames (another kept set) is not reused
    calls.clear()
    tagging.tag_in_chunks(items[1:], tag_batch, lambda it: it, part, batch_size=3)
    assert calls[0] == ["v1", "v2", "v3"]


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, 3))
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = similarity_align(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])


# --- real data end to end ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def kitchen20(sevenscenes, tmp_path_factory) -> Path:
    return sevenscenes_subset(sevenscenes, tmp_path_factory.mktemp("kitchen") / "redkitchen20", every=10, count=20)


@pytest.fixture(scope="module")
def kitchen_map(kitchen20, tmp_path_factory) -> tuple[Path, float]:
    out = tmp_path_factory.mktemp("kitchen_map") / "out"
    t0 = time.perf_counter()
    result = _build(pipeline.BuildTagMap(scene_dir=str(kitchen20), out_dir=str(out)))
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    return out, time.perf_counter() - t0


def test_sevenscenes_gt_poses_end_to_end(kitchen20, kitchen_map):
    from tagmap.mapdir.artifacts import load_map, read_manifest, read_pose_graph, read_proposals
    from tagmap.readers.sevenscenes import read_pose_file

    out, _ = kitchen_map
    tm = load_map(out)
    vps = tm.viewpoints
    assert len(vps) == 20
    # poses are the ground truth, as given (SfM skipped and said so); ingest re-orthonormalizes
    # the stored rotations (off by ~1e-4), translations stay exact
    for i, vid in enumerate(vps.viewpoint_id):
        gt = read_pose_file(kitchen20 / "frames" / f"{vid}.pose.txt")
        assert np.allclose(vps.T_world_cam[i][:3, 3], gt[:3, 3], atol=1e-9)
        assert np.allclose(vps.T_world_cam[i][:3, :3], gt[:3, :3], atol=2e-3)
    assert np.all(vps.fx == 585.0) and np.all(vps.width == 640)
    # depth statistics from the sensor; far plane = p80 (under the 10 m cap)
    assert np.all((vps.depth_median_m > 0.3) & (vps.depth_median_m < 4.0))
    assert np.allclose(vps.far_m, np.minimum(vps.depth_p80_m, 10.0))
    # every viewpoint carries its surface grid (230 B, from the sensor depth; issue 13)
    from tagmap.surface import decode_depth_grid

    assert all(g is not None and len(g) <= 256 for g in vps.depth_grid)
    _, g = decode_depth_grid(vps.depth_grid[0])
    assert 0.2 < np.nanmedian(g) < 5.0
    dropped = ~vps.kept
    assert np.all((vps.depth_mean_m[dropped] < 0.6) | (vps.depth_median_m[dropped] < 0.6))
    assert np.all((vps.depth_mean_m[vps.kept] >= 0.6) & (vps.depth_median_m[vps.kept] >= 0.6))
    assert vps.kept.sum() >= 10
    # tags from the default offline tagger on kept viewpoints only, proposals for the tags
    assert len(tm) > 0
    for t in tm.unique_tags():
        assert set(tm.viewpoints_for(t, kept_only=False)) <= set(vps.viewpoint_id[vps.kept])
    props = read_proposals(out / "proposals.parquet").to_pandas()
    assert set(props["tag"]) <= set(tm.unique_tags()) and len(props) > 0
    nodes, edges = read_pose_graph(out)
    assert nodes.num_rows == int(vps.kept.sum())
    assert np.all(edges.column("length_m").to_numpy() <= 2.0 + 1e-9)
    manifest = read_manifest(out / "manifest.json")
    assert set(manifest["parameters"]) == set(stages.STAGES)
    assert manifest["parameters"]["depth"]["min_depth_m"] == 0.6
    assert manifest["parameters"]["proposals"]["voxel_size_m"] == 0.2
    assert manifest["tagger"]["id"].startswith("efficientnet-lite0")
    assert manifest["scale"]["source"] == "given" and manifest["scale"]["sfm_ran"] is False
    assert manifest["inputs"]["scene"]["sha256"] == hashing.fingerprint_inputs(kitchen20)["sha256"]
    assert manifest["conventions"]["world_up"]["source"]
    # every key the build writes is part of the manifest's contract (schema and docs)
    repo = Path(__file__).resolve().parents[1]
    schema = json.loads((repo / "schemas" / "manifest.schema.json").read_text())
    docs = (repo / "docs" / "artifacts.md").read_text()
    for key in manifest:
        assert key in schema["properties"] and f"| `{key}` |" in docs, key
    assert (out / "mesh.ply").stat().st_size > 10_000
    assert not (out / "sparse").exists()
    assert workspace.leftover_temporaries(out) == []
    log = workspace.read_build_log(out)
    assert any(e["event"] == "note" and "SfM skipped" in e["message"] for e in log)


def test_info_and_verify_show_the_metric_scale_and_geometry(kitchen_map, capsys):
    from tagmap.cli import main
    from tagmap.mapdir.verify import geometry_checks

    out, _ = kitchen_map
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["metric_scale"]["source"] == "given" and manifest["geometry"]["errors"] == []
    assert manifest["geometry"]["registered_fraction"] == 1.0
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "metric scale: 1 m per unit, given" in text and "geometry: 20/20 frames posed" in text
    assert main(["verify", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ok    metric scale" in text and "ok    geometry" in text and text.rstrip().endswith("consistent")
    # warnings are printed as warn lines and keep the exit code at 0 (a published map has no errors)
    warned = {**manifest, "geometry": {**manifest["geometry"], "warnings": ["only 6 of 10 frames (60 %) have poses"]}}
    checks = geometry_checks(warned)
    assert [c.get("warning", False) for c in checks] == [False, False, True] and all(c["ok"] for c in checks)


def test_rerun_of_finished_scene_does_nothing_quickly(kitchen20, kitchen_map):
    out, _ = kitchen_map
    before = stages_run(out)
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.parquet")}
    t0 = time.perf_counter()
    result = _build(pipeline.BuildTagMap(scene_dir=str(kitchen20), out_dir=str(out)))
    elapsed = time.perf_counter() - t0
    assert (
        result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS_WITH_RETRY
        or result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS
    )
    assert "complete ones were encountered" in result.summary_text and "ran successfully" not in result.summary_text
    assert stages_run(out) == before
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.parquet")} == mtimes
    assert elapsed < 10.0


def test_changed_min_depth_rebuilds_only_affected_stages(kitchen20, kitchen_map, tmp_path):
    import shutil

    out0, _ = kitchen_map
    out = tmp_path / "out"
    shutil.copytree(out0, out)  # keep the module's map as it is for the other tests
    n_before = len(stages_run(out))
    result = _build(pipeline.BuildTagMap(scene_dir=str(kitchen20), out_dir=str(out), min_depth_m=1.2))
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    assert sorted(stages_run(out)[n_before:]) == sorted(DOWNSTREAM_OF_DEPTH)
    from tagmap.mapdir.artifacts import load_map, read_manifest

    vps = load_map(out).viewpoints
    assert np.all((vps.depth_mean_m[vps.kept] >= 1.2) & (vps.depth_median_m[vps.kept] >= 1.2))
    assert read_manifest(out / "manifest.json")["parameters"]["depth"]["min_depth_m"] == 1.2
    # the superseded stage folders are pruned: OUT keeps one folder per stage (trust item 14)
    assert len([p for p in (out / "stages").iterdir()]) == len(stages.STAGES)
    # going back to the old value rebuilds the pruned stages and republishes the old artifacts
    result = _build(pipeline.BuildTagMap(scene_dir=str(kitchen20), out_dir=str(out)))
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS
    assert sorted(stages_run(out)[n_before:]) == sorted(DOWNSTREAM_OF_DEPTH * 2)
    a, b = final_artifacts(out0), final_artifacts(out)
    for name in a:
        assert a[name].equals(b[name]), name


@pytest.fixture(scope="module")
def apartment(tmp_path_factory) -> Path:
    return procedural_scene(tmp_path_factory.mktemp("apartment") / "apartment", seed=3, n_rooms=2, n_frames=12)


def test_procedural_scene_with_labels_tagger_and_two_workers(apartment, tmp_path):
    from tagmap.mapdir.artifacts import load_map, read_manifest, read_proposals

    out = tmp_path / "out"
    result = _build(pipeline.BuildTagMap(scene_dir=str(apartment), out_dir=str(out)), workers=2)
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    assert sorted(set(stages_run(out))) == sorted(stages.STAGES)
    assert len(stages_run(out)) == len(stages.STAGES)  # each stage exactly once
    tm = load_map(out)
    instances = json.loads((apartment / "instances.json").read_text())["instances"]
    classes = {i["class"] for i in instances}
    assert tm.unique_tags() and set(tm.unique_tags()) <= classes
    manifest = read_manifest(out / "manifest.json")
    assert manifest["tagger"]["id"].startswith("labels")
    assert manifest["conventions"]["world_up"]["vector"] == [0, 0, 1]
    props = read_proposals(out / "proposals.parquet").to_pandas()
    assert len(props) > 0


# --- configuration -----------------------------------------------------------------------------
def test_luigi_cfg_documents_every_parameter_and_sets_exit_codes():
    import configparser

    text = (Path(pipeline.__file__).parent / "luigi.cfg").read_text()
    import re

    for name in pipeline.BuildTagMap.get_param_names():
        assert re.search(rf"^#\s+{name}\b|[/ ]{name}\b", text, flags=re.M), f"luigi.cfg does not document {name}"
    for name in pipeline.BuildTagMaps.get_param_names():
        assert name in text, name
    cfg = configparser.ConfigParser()
    cfg.read_string(text)
    assert int(cfg["retcode"]["task_failed"]) > 0 and int(cfg["retcode"]["scheduling_error"]) > 0
    assert cfg["core"]["autoload_range"] == "false"
    assert int(cfg["resources"]["gpu"]) == 1
    assert pipeline.Tagging.resources == {"gpu": 1}
    for option in ("device", "batch-size"):
        assert option in cfg["tagger"]
    for documented in ("checkpoint:", "config:", "tag-list:", "thresholds:"):
        assert f"# {documented}" in text


def test_tagger_section_of_luigi_cfg_feeds_the_ram_options(tmp_path, monkeypatch):
    cfg = tmp_path / "luigi.cfg"
    cfg.write_text(
        "[tagger]\ncheckpoint: /models/ram.pth\ntag-list: /models/tags.txt\nthresholds: /models/th.txt\n"
        "config: /models/ram.json\n"
    )
    luigi.configuration.add_config_path(str(cfg))
    try:
        task = pipeline.BuildTagMap(scene_dir=str(tmp_path), out_dir=str(tmp_path / "out"))
        assert task.tagger_checkpoint == "/models/ram.pth" and task.tag_list == "/models/tags.txt"
        assert task.thresholds == "/models/th.txt" and task.tagger_config == "/models/ram.json"
        opts = TaggingOptions(
            tagger_checkpoint=task.tagger_checkpoint,
            tagger_config=task.tagger_config,
            tag_list=task.tag_list,
            thresholds=task.thresholds,
            batch_size=4,
            tagger_device="cpu",
        ).tagger_kwargs("ram")
        assert opts == {
            "checkpoint": "/models/ram.pth",
            "model_config": "/models/ram.json",
            "tag_list": "/models/tags.txt",
            "thresholds": "/models/th.txt",
            "batch_size": 4,
            "device": "cpu",
        }
    finally:
        config = luigi.configuration.get_config()
        config._config_paths.remove(str(cfg))
        config.reload()


# --- SfM and a COLMAP model through the poses stage ------------------------------------------------
def test_sfm_on_images_and_depth_registers_and_is_accurate(sevenscenes, tmp_path):
    """Images + depth only (GT poses ignored), 24 frames at reduced size: >= 95 % registered, scale
    fitted to depth within 2 % of the similarity scale to ground truth, median centre error <= 5 cm."""
    scene = sevenscenes_subset(sevenscenes, tmp_path / "kitchen24", every=8, count=24)
    out = tmp_path / "out"
    task = pipeline.Poses(scene_dir=str(scene), out_dir=str(out), poses="sfm-aligned", sfm_max_image_size=480)
    result = _build(task)
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    record = json.loads((task.stage_path / poses_stage.RECORD_FILE).read_text())
    print(
        "SfM 24 frames:",
        {k: record[k] for k in ("n_registered", "alignment_residual_scale", "alignment_median_centre_error_m")},
    )
    assert record["sfm_ran"] and record["n_registered"] >= 0.95 * 24
    assert abs(record["alignment_residual_scale"] - 1.0) <= 0.02
    assert record["alignment_median_centre_error_m"] <= 0.05
    assert (task.stage_path / "sparse").is_dir()
    assert not (task.stage_path / "database.db").exists()


def test_colmap_model_input_needs_a_scale_then_builds(shared_data, tmp_path):
    import shutil

    from pipeline_helpers import run_luigi

    scene = Path(shutil.copytree(shared_data / "maupertuis_colmap_kapture", tmp_path / "maupertuis"))
    out = tmp_path / "out"
    proc = run_luigi(["tagmap.Proposals", "--scene-dir", str(scene), "--out-dir", str(out), "--local-scheduler"])
    assert proc.returncode != 0
    assert any("--assume-metric" in line for line in proc.stderr.splitlines() if line.startswith("tagmap: error:"))
    out2 = tmp_path / "out2"
    task = pipeline.BuildTagMap(
        scene_dir=str(scene), out_dir=str(out2), assume_metric=True, far_cap_m=10.0, depth_filter=False
    )
    result = _build(task)
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    from tagmap.mapdir.artifacts import load_map, read_manifest

    vps = load_map(out2).viewpoints
    assert len(vps) == 4
    manifest = read_manifest(out2 / "manifest.json")
    assert "metric_declared" in manifest["scale"]["scale_source"]
    assert manifest["scene"]["input_format"] == "colmap"
    assert (out2 / "mesh.ply").exists()


def test_photos_only_build_with_paths_relative_to_the_working_folder(sevenscenes, tmp_path):
    """`--scene-dir photos --out-dir out` from the folder above both: SfM undistorts to PINHOLE
    inside OUT, and tagging must find those images (they were once looked up under photos/out/)."""
    import shutil

    from pipeline_helpers import run_luigi

    photos = tmp_path / "photos"
    photos.mkdir()
    for color in sorted((sevenscenes / "frames").glob("frame-*.color.jpg"))[::10][:20]:
        shutil.copyfile(color, photos / color.name.replace(".color", ""))  # plain photos, no 7-Scenes names
    proc = run_luigi(
        [
            "BuildTagMap",
            "--scene-dir",
            "photos",
            "--out-dir",
            "out",
            "--assume-metric",
            "--sfm-max-image-size",
            "320",
            "--local-scheduler",
        ],
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    from tagmap.mapdir.artifacts import load_map, read_manifest

    out = tmp_path / "out"
    manifest = read_manifest(out / "manifest.json")
    assert manifest["scale"]["sfm_ran"] is True
    vps = load_map(out).viewpoints
    assert len(vps) >= 15
    undistorted = [p for p in vps.image_path if "undistorted" in p]
    assert undistorted, "SfM on photos estimates a distorted camera and undistorts it"
    for p in undistorted:
        assert Path(p).is_absolute() and Path(p).is_file() and Path(p).is_relative_to(out.resolve())


# --- full-size runs (make test-all) --------------------------------------------------------------
@pytest.mark.slow
def test_sevenscenes_all_200_frames_gt_poses(sevenscenes, tmp_path):
    from tagmap.mapdir.artifacts import load_map

    out = tmp_path / "out"
    result = _build(pipeline.BuildTagMap(scene_dir=str(sevenscenes), out_dir=str(out), tagger_threads=1))
    assert result.status == luigi.execution_summary.LuigiStatusCode.SUCCESS, result.summary_text
    tm = load_map(out)
    assert len(tm.viewpoints) == 200 and tm.viewpoints.kept.sum() >= 100 and len(tm) > 0
    assert workspace.leftover_temporaries(out) == []


def test_demo_runs_and_draws(tmp_path):
    """What `make demo` runs (smaller): every stage through SfM, tags, two localizations, a picture."""
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "tagmap.demo", "--out", str(tmp_path / "demo"), "--frames", "24", "--rooms", "2"],
        cwd=Path(pipeline.__file__).parent.parent,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "localize_tag(" in proc.stdout and "tags (" in proc.stdout
    assert "registered by SfM" in proc.stdout
    # part 4 of issue 13: object boxes by surface voting, a room proposal, the walk between the objects
    assert "with {'voting': 'surface'" in proc.stdout, proc.stdout[-3000:]
    assert "(a room tag; the map's own proposals)" in proc.stdout, proc.stdout[-3000:]
    assert "region_region_dist(" in proc.stdout and '"method": "pose_graph"' in proc.stdout
    # each drawn box reports how far it is from the ground truth (centre and box)
    assert proc.stdout.count("'s centre, ") == 2 and proc.stdout.count(" m from its box") == 2, proc.stdout[-3000:]
    # ... and the picture claims the boxes sit on their objects: each centre within 0.3 m of a
    # ground-truth box of its class (measured 0.05 and 0.00 m on this seed and size)
    import re

    gaps = [float(g) for g in re.findall(r"centre, (\d+\.\d+) m from its box", proc.stdout)]
    assert len(gaps) == 2 and max(gaps) <= 0.3, proc.stdout[-3000:]
    png = tmp_path / "demo" / "demo.png"
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    view, top = tmp_path / "demo" / "view.html", tmp_path / "demo" / "topdown.png"  # make demo ends with both
    assert f"viewer: {view}" in proc.stdout and f"top-down: {top}" in proc.stdout
    assert 5_000_000 < view.stat().st_size <= 20_000_000 and top.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_replaces_its_own_older_scene_but_not_a_foreign_folder(tmp_path, capsys):
    from tagmap import demo

    old = tmp_path / "scene"  # what an earlier demo left: its args file, no generator marker
    old.mkdir()
    (old / "cameras.json").write_text("{}")
    (old / ".demo-args.json").write_text("{}")
    demo.generate(old, seed=0, rooms=1, frames=4, width=64, height=48)
    assert (old / "tagmap-generated.json").is_file() and (old / "scene.json").is_file()
    foreign = tmp_path / "out" / "scene"  # e.g. a 3D Gaussian Splatting output: refused in one line, kept
    foreign.mkdir(parents=True)
    (foreign / "cameras.json").write_text("{}")
    argv = ["--out", str(tmp_path / "out"), "--frames", "4", "--rooms", "1", "--width", "64", "--height", "48"]
    assert demo.main(argv) == 2
    assert "not made by tagmap generate-scene" in capsys.readouterr().err
    assert (foreign / "cameras.json").read_text() == "{}"
