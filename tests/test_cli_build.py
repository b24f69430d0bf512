"""`tagmap build SCENE OUT`: the plain driver's command, with BuildTagMap's flags, writes the same
folders as Luigi; progress on stderr, one `tagmap build: error: ...` line and exit 2 on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pipeline_helpers import procedural_scene, run_luigi

from tagmap.cli import build_parser

TAGMAP = str(Path(sys.executable).with_name("tagmap"))
# the same flags for both commands: Luigi's names and value syntax
FLAGS = ["--tagger", "labels", "--min-depth-m", "0.5", "--tagger-threads", "1", "--crop-ensemble", "false"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return procedural_scene(tmp_path_factory.mktemp("cli_build") / "flat", seed=4, n_rooms=2, n_frames=8)


def _tagmap(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([TAGMAP, *args], capture_output=True, text=True, timeout=timeout)


def _published(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name != "stages")


def test_tagmap_build_writes_what_luigi_writes(scene, tmp_path):
    by_cli, by_luigi = tmp_path / "cli", tmp_path / "luigi"
    done = _tagmap("build", str(scene), str(by_cli), *FLAGS)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and f"built {by_cli}" in done.stderr  # progress on stderr only
    luigi = run_luigi(
        ["BuildTagMap", "--scene-dir", str(scene), "--out-dir", str(by_luigi), *FLAGS, "--local-scheduler"]
    )
    assert luigi.returncode == 0, luigi.stderr[-3000:]
    assert _published(by_cli) == _published(by_luigi)
    assert {"manifest.json", "tags.parquet", "proposals.parquet", "mesh.ply"} <= set(_published(by_cli))
    a = json.loads((by_cli / "manifest.json").read_text())
    b = json.loads((by_luigi / "manifest.json").read_text())
    assert a["stages"] == b["stages"] and a["parameters"] == b["parameters"]
    assert a["parameters"]["tagging"]["tagger"] == "labels" and a["parameters"]["tagging"]["crop_ensemble"] is False
    assert sorted(p.name for p in (by_cli / "stages").iterdir()) == sorted(
        p.name for p in (by_luigi / "stages").iterdir()
    )
    # again: already published, nothing to do
    again = _tagmap("build", "--scene-dir", str(scene), "--out-dir", str(by_cli), *FLAGS)
    assert again.returncode == 0 and json.loads((by_cli / "manifest.json").read_text())["stages"] == a["stages"]


def test_tagmap_build_bad_input_is_one_line_and_exit_2(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = _tagmap("build", str(empty), str(tmp_path / "out"), "--tagger", "labels")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().splitlines()[-1].startswith("tagmap build: error: ") and "empty" in bad.stderr
    value = _tagmap("build", str(empty), str(tmp_path / "out2"), "--min-depth-m", "-1")
    assert value.returncode == 2 and "Traceback" not in value.stderr
    assert value.stderr.strip().splitlines()[-1].startswith("tagmap build: error: --min-depth-m")
    assert not (tmp_path / "out2").exists()  # refused before anything is written
    missing = _tagmap("build", str(empty))
    assert missing.returncode == 2 and "tagmap build SCENE OUT" in missing.stderr


def test_build_flags_are_the_luigi_parameters():
    from tagmap.stages.options import STAGE_OPTIONS, option_names

    help_text = build_parser()._subparsers._group_actions[0].choices["build"].format_help()
    shown = {f.flag for cls in STAGE_OPTIONS.values() for f in cls.option_fields() if not f.experimental}
    assert all(f"{flag} " in help_text or f"{flag}," in help_text for flag in shown)
    assert {f.flag for cls in STAGE_OPTIONS.values() for f in cls.option_fields()} == {
        "--" + name.replace("_", "-") for name in option_names()
    }  # one flag per Luigi parameter, named like it

    def parsed(*flags: str) -> dict:
        args = vars(build_parser().parse_args(["build", "S", "O", *flags]))
        args.pop("func")
        return args

    assert parsed("--depth-filter", "false") == parsed("--no-depth-filter")
    assert parsed("--depth-filter") == parsed("--depth-filter", "true")
    assert parsed("--skip-bad-frames") != parsed()
