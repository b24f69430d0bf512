"""One spelling per idea on the command line (issue 19): `-o FILE` for a file written, `--out-dir DIR`
for a folder, units in the names of physical quantities (`--spacing-m`, `--hfov-deg`, `--timeout-s`,
`--width-px`); the older spellings stay accepted, hidden from `--help`, and mean the same. `tagmap
tag` takes its flags and defaults from the pipeline's TaggingOptions."""

from __future__ import annotations

import inspect
import json
import re

import pytest

from tagmap.cli import build_parser, main

# (command, operands, new spelling, old spelling, value): the old spelling is a hidden alias
RENAMED = [
    ("ablate", [], "--out-dir", "--out", "abl"),
    ("memory", [], "--out-dir", "--out", "mem"),
    ("simulate-views", ["PREFIX"], "--out-dir", "--out", "views"),
    ("simulate-views", ["PREFIX", "--out-dir", "v"], "--spacing-m", "--spacing", "0.5"),
    ("simulate-views", ["PREFIX", "--out-dir", "v"], "--pitch-deg", "--pitch", "-10"),
    ("evaluate", ["MAP", "--gt", "GT"], "--out-dir", "--out", "report"),
    ("evaluate", ["MAP", "--gt", "GT"], "--spacing-m", "--spacing", "0.25"),
    ("find", ["ROOT", "fridge", "--near", "sink"], "--within-m", "--within", "2"),
    ("export", ["MAP", "--format", "ply"], "-o", "--output", "m.ply"),
    ("export", ["MAP", "--format", "ply", "-o", "m.ply"], "--frustum-depth-m", "--frustum-depth", "0.5"),
    ("view", ["MAP"], "-o", "--output", "v.html"),
    ("view", ["MAP"], "--frustum-depth-m", "--frustum-depth", "0.5"),
    ("topdown", ["MAP"], "-o", "--output", "t.png"),
    ("catalog", ["ROOT"], "-o", "--output", "c.parquet"),
    ("generate-scene", ["flat"], "--hfov-deg", "--hfov", "70"),
    ("generate-scene", ["flat"], "--width-px", "--width", "64"),
    ("generate-scene", ["flat"], "--height-px", "--height", "48"),
    ("ask", ["MAP", "where is the fridge"], "--timeout-s", "--timeout", "5"),
    ("chat", ["MAP"], "--timeout-s", "--timeout", "5"),
    ("tag", ["a.png"], "--tagger-checkpoint", "--checkpoint", "w.pth"),
    ("tag", ["a.png"], "--tagger-config", "--model-config", "c.json"),
    ("tag", ["a.png"], "--tagger-device", "--device", "cuda"),
]


def _help(command: str) -> str:
    return build_parser()._subparsers._group_actions[0].choices[command].format_help()


def _named(text: str, flag: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text) is not None


def _parsed(argv: list[str]) -> dict:
    args = vars(build_parser().parse_args(argv))
    args.pop("func")
    return args


@pytest.mark.parametrize(("command", "operands", "new", "old", "value"), RENAMED, ids=lambda v: str(v))
def test_old_spellings_mean_the_same_and_only_the_new_one_is_in_the_help(command, operands, new, old, value):
    assert _parsed([command, *operands, old, value]) == _parsed([command, *operands, new, value])
    text = _help(command)
    assert _named(text, new) and not _named(text, old)


def test_a_required_output_flag_is_required_in_either_spelling_and_given_once():
    with pytest.raises(SystemExit) as missing:
        build_parser().parse_args(["ablate", "scene"])
    assert missing.value.code == 2
    with pytest.raises(SystemExit) as twice:
        build_parser().parse_args(["ablate", "scene", "--out", "a", "--out-dir", "b"])
    assert twice.value.code == 2


def test_generate_scene_old_and_new_spellings_write_the_same_scene(tmp_path, capsys):
    small = ["--frames", "2", "--rooms", "1", "--seed", "3", "--quiet"]
    assert (
        main(["generate-scene", str(tmp_path / "old"), *small, "--width", "40", "--height", "32", "--hfov", "70"]) == 0
    )
    new = ["--width-px", "40", "--height-px", "32", "--hfov-deg", "70"]
    assert main(["generate-scene", "--out-dir", str(tmp_path / "new"), *small, *new]) == 0
    old_cams = json.loads((tmp_path / "old" / "cameras.json").read_text())
    assert old_cams == json.loads((tmp_path / "new" / "cameras.json").read_text())
    capsys.readouterr()
    assert main(["generate-scene", str(tmp_path / "a"), "--out-dir", str(tmp_path / "b"), *small]) == 2
    assert "give the output folder once" in capsys.readouterr().err


# --- tagmap tag: the pipeline's tagging options -------------------------------------------------------------------
def test_tag_defaults_are_the_pipelines():
    from tagmap.cli.tag import tagging_options
    from tagmap.stages.options import TaggingOptions

    assert tagging_options(build_parser().parse_args(["tag", "a.png"])) == TaggingOptions()
    assert TaggingOptions().tagger == "auto" and TaggingOptions().crop_ensemble  # crop ensemble on, on purpose
    off = tagging_options(build_parser().parse_args(["tag", "a.png", "--no-crop-ensemble"]))
    assert off == TaggingOptions(crop_ensemble=False)
    every = {f.flag for f in TaggingOptions.option_fields()}
    assert all(_named(_help("tag"), flag) for flag in every)


def test_tag_help_gives_the_labels_taggers_real_min_pixel_fraction():
    from tagmap.taggers.labels import LabelsTagger

    real = inspect.signature(LabelsTagger).parameters["min_pixel_fraction"].default
    text = " ".join(_help("tag").split())
    assert f"image (default {real:g})" in text


def test_tag_runs_the_crop_ensemble_by_default_and_auto_picks_labels(tmp_path, capsys):
    from test_taggers import _scene

    image = str(_scene(tmp_path) / "images" / "000000.png")

    def tags(*flags: str) -> list[str]:
        assert main(["tag", "--json", *flags, image]) == 0
        return [t["tag"] for t in json.loads(capsys.readouterr().out)[0]["tags"]]

    full = tags("--tagger", "labels", "--no-crop-ensemble")
    assert full == ["kitchen", "fridge", "chair"]  # the chair is in the top rows, outside the 5 % crop
    assert tags() == tags("--tagger", "labels", "--crop-ensemble") == ["kitchen", "fridge"]
    # the labels options reach the tagger: a 3 % floor drops the 2 % chair
    assert tags("--no-crop-ensemble", "--labels-min-pixel-fraction", "0.03") == ["kitchen", "fridge"]
