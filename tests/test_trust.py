"""Issue 10 (trust), one test per item: each failed on main d33c833."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tagmap.cli import main
from tagmap.errors import InputError
from tagmap.ingest import ingest_scene
from tagmap.mapdir import workspace
from tagmap.mapdir.hashing import fingerprint_inputs
from tagmap.stages import stage_hashes
from tagmap.stages.options import BuildOptions, IngestOptions, TaggingOptions
from tagmap.stages.runner import run_stage


def _radial_model(shared_data, scene, name_of=None):
    """A SIMPLE_RADIAL copy of the Maupertuis COLMAP model (images linked), written as text."""
    import pycolmap

    src = shared_data / "maupertuis_colmap_kapture"
    (scene / "sparse").mkdir(parents=True, exist_ok=True)
    if not (scene / "images").exists():
        (scene / "images").symlink_to(src / "images")
    rec = pycolmap.Reconstruction()
    rec.read_text(str(src / "sparse"))
    cam = rec.cameras[1]
    f, cx, cy = cam.params
    radial = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", f, cam.width, cam.height)
    radial.params = [f, cx, cy, 0.02]
    rec.cameras[1] = radial
    if name_of is not None:
        for im in rec.images.values():
            im.name = name_of(im.name)
    rec.write_text(str(scene / "sparse"))
    return rec


def _run_ingest(scene, out, options=None):
    options = options or BuildOptions()
    h = stage_hashes(scene, options.stages())["ingest"]
    return run_stage(out, scene, "ingest", h, options.stages()["ingest"], {}, {}).frames(), h


# 1 ---------------------------------------------------------------------------------------------------
def test_undistortion_lives_in_out_and_follows_model_edits(shared_data, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # OUT relative to the working folder (docs/pipeline.md: it must work)
    scene, out = tmp_path / "radial", Path("out")
    _radial_model(shared_data, scene)
    shared_cache = Path(tempfile.gettempdir()) / "tagmap-undistorted"
    before = set(shared_cache.iterdir()) if shared_cache.is_dir() else set()
    frames, h = _run_ingest(scene, out)
    stage = workspace.stage_dir(out, "ingest", h)
    assert stage.is_absolute()
    assert all(Path(f.image_path).is_relative_to(stage / "undistorted") for f in frames)
    assert all(Path(f.image_path).is_file() for f in frames)
    assert (set(shared_cache.iterdir()) if shared_cache.is_dir() else set()) == before
    # a new pose (COLMAP >= 3.12 keeps poses in frames.txt, older models in images.txt)
    model = scene / "sparse" / ("frames.txt" if (scene / "sparse" / "frames.txt").is_file() else "images.txt")
    tx = 6 if model.name == "frames.txt" else 5
    text = model.read_text().splitlines()
    i = next(k for k, line in enumerate(text) if line and not line.startswith("#"))
    parts = text[i].split()
    parts[tx] = str(float(parts[tx]) + 0.5)
    text[i] = " ".join(parts)
    model.write_text("\n".join(text) + "\n")
    frames2, h2 = _run_ingest(scene, out)
    assert h2 != h
    moved = [np.linalg.norm(a.T_world_cam[:3, 3] - b.T_world_cam[:3, 3]) for a, b in zip(frames, frames2)]
    assert max(moved) == pytest.approx(0.5, abs=1e-6)


# 8 ---------------------------------------------------------------------------------------------------
def test_colmap_image_names_must_stay_inside_the_images_folder(shared_data, tmp_path):
    scene = tmp_path / "escape"
    _radial_model(shared_data, scene, name_of=lambda n: "../../escape.jpg" if n.endswith("0.jpg") else n)
    with pytest.raises(InputError, match=r"image name: '\.\./\.\./escape\.jpg' points outside"):
        ingest_scene(scene, undistort_dir=tmp_path / "u", progress=False)
    assert not (tmp_path / "escape.jpg").exists() and not (tmp_path.parent / "escape.jpg").exists()


def _nerfstudio(scene, frames, **top):
    scene.mkdir(parents=True, exist_ok=True)
    doc = {"fl_x": 100.0, "fl_y": 100.0, "cx": 64.0, "cy": 48.0, "w": 128, "h": 96, **top, "frames": frames}
    (scene / "transforms.json").write_text(json.dumps(doc))


def _checker(path, seed=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(path)


def _pose(x):
    T = np.eye(4)
    T[0, 3] = x
    return T.tolist()


def test_nerfstudio_paths_outside_the_scene_are_refused(tmp_path):
    _checker(tmp_path / "elsewhere.png")
    scene = tmp_path / "ns"
    _nerfstudio(scene, [{"file_path": "../elsewhere.png", "transform_matrix": _pose(0)}])
    with pytest.raises(InputError, match="frame 0 file_path: '../elsewhere.png' points outside"):
        ingest_scene(scene, progress=False)


# 15 --------------------------------------------------------------------------------------------------
def test_nerfstudio_opencv_distortion_is_undistorted(tmp_path):
    scene = tmp_path / "ns"
    for i in range(3):
        _checker(scene / "images" / f"{i}.png", seed=i)
    frames = [{"file_path": f"images/{i}.png", "transform_matrix": _pose(0.1 * i)} for i in range(3)]
    _nerfstudio(scene, frames, camera_model="OPENCV", k1=-0.05, k2=0.01, p1=0.001, p2=-0.001)
    table = ingest_scene(scene, undistort_dir=tmp_path / "u", progress=False)
    assert table.extra["undistorted_from"] == ["OPENCV"]
    assert all(Path(f.image_path).is_relative_to(tmp_path / "u" / "images") for f in table)
    k = table[0].intrinsics
    assert Image.open(table[0].image_path).size == (k.width, k.height)
    given = [np.asarray(f["transform_matrix"]) @ np.diag([1.0, -1, -1, 1]) for f in frames]
    for f, T in zip(table, given):  # poses unchanged (OpenGL -> OpenCV axes only)
        assert np.allclose(f.T_world_cam, T, atol=1e-9)


def test_hloc_layout_with_images_dir_and_up_recorded(shared_data, tmp_path):
    import pycolmap

    src = shared_data / "maupertuis_colmap_kapture"
    scene = tmp_path / "hloc"
    (scene / "outputs" / "sfm").mkdir(parents=True)
    (scene / "datasets").mkdir()
    (scene / "datasets" / "photos").symlink_to(src / "images")
    rec = pycolmap.Reconstruction()
    rec.read_text(str(src / "sparse"))
    rec.write_text(str(scene / "outputs" / "sfm"))
    with pytest.raises(InputError, match="--images-dir"):
        ingest_scene(scene, progress=False)
    table = ingest_scene(scene, images_dir="datasets/photos", up="-y", progress=False)
    assert len(table) == 4 and all(Path(f.image_path).is_file() for f in table)
    assert table.extra["colmap_model"].endswith("outputs/sfm")
    assert table.world_up == [0.0, -1.0, 0.0] and table.extra["world_up_source"] == "--up"
    with pytest.raises(InputError, match="--images-dir: '../x' points outside"):
        ingest_scene(scene, images_dir="../x", progress=False)
    with pytest.raises(InputError, match="--up 'sideways'"):
        ingest_scene(scene, images_dir="datasets/photos", up="sideways", progress=False)
    assert IngestOptions.option_field("images_dir").flag == "--images-dir"


# 7, 11 -----------------------------------------------------------------------------------------------
def test_out_inside_the_scene_and_fifos_are_not_inputs(tmp_path):
    scene = tmp_path / "photos"
    _checker(scene / "a.png")
    before = fingerprint_inputs(scene)["sha256"]
    out = scene / "out"
    (out / "stages" / "ingest-x").mkdir(parents=True)
    (out / "tagmap-scene.json").write_text("{}")
    (out / "viewpoints.parquet").write_bytes(b"x")
    os.mkfifo(scene / "pipe")
    assert fingerprint_inputs(scene)["sha256"] == before  # no hang, no change
    (out / "tagmap-scene.json").unlink()
    (out / "build.lock").write_text("")  # a first build, before it claims OUT
    assert fingerprint_inputs(scene)["sha256"] == before


def test_out_dir_that_is_a_file_or_read_only_is_one_line(tmp_path, monkeypatch):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="is a file, not a folder"):
        workspace.check_writable_out_dir(f)
    with pytest.raises(InputError, match="is a file, not a folder"):
        workspace.check_writable_out_dir(f / "out")
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    # root ignores permission bits: the folder answers as a read-only one would
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == ro else real_access(p, mode))
    with pytest.raises(InputError, match=r"ro/out: the folder .*ro is read-only; make it writable or pass another"):
        workspace.check_writable_out_dir(ro / "out")


# 6 ---------------------------------------------------------------------------------------------------
def test_only_our_temporaries_count_and_are_removed(tmp_path):
    from tagmap.mapdir.atomic import is_stale_temporary, process_tag, remove_temporaries
    from tagmap.mapdir.publish import FINAL_DIRS, FINAL_FILES, MANIFEST_FILE

    scene = tmp_path / "s"
    _checker(scene / "a.png")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".git").mkdir()
    (out / ".notes.tmp").write_text("mine")
    assert not workspace.owns_out_dir(out, scene)  # hidden files of others: not an empty OUT
    with pytest.raises(InputError):
        workspace.claim_out_dir(out, scene, fingerprint_inputs(scene))
    dead = f".viewpoints.parquet.tmp-{process_tag().rsplit('-', 1)[0]}-999999999-abc123"
    live = f".viewpoints.parquet.tmp-{process_tag()}-abc123"
    for name in (dead, live, ".x.old-foo"):
        (out / name).write_text("t")
    assert is_stale_temporary(dead) and not is_stale_temporary(live)
    assert [p.name for p in remove_temporaries(out, (*FINAL_FILES, *FINAL_DIRS, MANIFEST_FILE))] == [dead]
    assert {p.name for p in out.iterdir()} == {".git", ".notes.tmp", live, ".x.old-foo"}


# 5 ---------------------------------------------------------------------------------------------------
def test_generate_scene_never_replaces_a_folder_it_did_not_make(tmp_path):
    splat = tmp_path / "gaussian-splatting-output"
    splat.mkdir()
    (splat / "cameras.json").write_text("[]")
    (splat / "point_cloud.ply").write_text("precious")
    assert main(["generate-scene", str(splat), "--frames", "2", "--rooms", "1", "--width", "32", "--height", "24"]) == 2
    assert (splat / "point_cloud.ply").read_text() == "precious"
    mine = tmp_path / "mine"
    assert main(["generate-scene", str(mine), "--frames", "2", "--rooms", "1", "--width", "32", "--height", "24"]) == 0
    assert (mine / "tagmap-generated.json").is_file()
    assert main(["generate-scene", str(mine), "--frames", "3", "--rooms", "1", "--width", "32", "--height", "24"]) == 0


# 12 --------------------------------------------------------------------------------------------------
def test_run_only_settings_are_out_of_the_hashes(tmp_path):
    scene = tmp_path / "s"
    _checker(scene / "a.png")
    base = stage_hashes(scene, BuildOptions().stages())
    assert stage_hashes(scene, BuildOptions.from_flat(tagger_threads=7, tagger_device="cuda:1").stages()) == base
    assert stage_hashes(scene, BuildOptions.from_flat(batch_size=3).stages())["tagging"] != base["tagging"]
    assert "numerics" in TaggingOptions().hash_dict()
    assert not TaggingOptions.option_field("tagger_device").significant


# 2 ---------------------------------------------------------------------------------------------------
def test_cli_reads_the_published_proposals_like_the_tools(tmp_path, capsys):
    from test_cli_core import small_map

    from tagmap.localization import LocalizationOptions, localize_all
    from tagmap.mapdir import artifacts
    from tagmap.tools import TagMapTools

    d = tmp_path / "map"
    tm = small_map()
    artifacts.save_map(d, tm, artifacts.build_manifest())
    # not the CLI's defaults (levels are the paper's containment suppression, hence the preset)
    params = LocalizationOptions.preset("paper", voxel_size_m=0.3, levels=(0.5,))
    artifacts.write_proposals(d / "proposals.parquet", localize_all(tm, params))
    assert main(["localize", str(d), " MUG ", "--json"]) == 0  # resolved like the tools: case, spaces
    cli = json.loads(capsys.readouterr().out)
    tools = TagMapTools.open(d).localize_tag("mug")
    assert [r["proposal_id"] for r in cli] == [p["id"] for p in tools["proposals"]]
    assert {r["level"] for r in cli} == {0.5}
    assert main(["localize", str(d), "zzzz qqq"]) == 2
    err = capsys.readouterr().err
    assert "nearest tags by meaning: " in err and err.strip().split("nearest tags by meaning: ")[1]
    assert main(["localize", str(d), "   "]) == 2  # nothing to compare: still suggestions
    assert "mug" in capsys.readouterr().err


# 14 --------------------------------------------------------------------------------------------------
def test_clean_removes_superseded_stage_folders_only(tmp_path):
    from tagmap.mapdir.cleanup import clean_out_dir

    out = tmp_path / "out"
    a, b, c = "ingest-aaaaaaaaaaaa", "ingest-bbbbbbbbbbbb", "ingest-cccccccccccc.partial"
    for name in (a, b, c):
        (out / "stages" / name).mkdir(parents=True)
    (out / "stages" / a / "stage.json").write_text("{}")
    (out / "stages" / b / "stage.json").write_text("{}")
    (out / "stages" / "user-folder").mkdir()
    (out / "stages" / "ingest-not-a-hash").mkdir()  # a stage's name, not a stage folder's: not ours
    (out / "stages" / "ingest-not-a-hash" / "stage.json").write_text("{}")
    (out / "tagmap-scene.json").write_text("{}")
    (out / "transcripts").mkdir()
    (out / "manifest.json").write_text(json.dumps({"stages": {"ingest": {"dir": f"stages/{a}"}}}))
    result = clean_out_dir(out, dry_run=True)
    assert sorted(result["removed"]) == [f"stages/{b}", f"stages/{c}"]
    assert (out / "stages" / b).is_dir()
    assert main(["clean", str(out)]) == 0
    left = sorted(p.name for p in (out / "stages").iterdir())
    assert left == [a, "ingest-not-a-hash", "user-folder"] and (out / "transcripts").is_dir()
    assert main(["clean", str(tmp_path / "nothing")]) == 2
    shutil.rmtree(out)
