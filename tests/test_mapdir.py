"""The map directory package tagmap.mapdir (docs/architecture.md, "The map directory package"):
the old module paths still import as the same module objects, the one cleanup of temporaries,
and stage folders told by their name and record."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from tagmap import MOVED_MODULES
from tagmap.mapdir import atomic, workspace

REPO = Path(__file__).resolve().parents[1]
HOST = socket.gethostname()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("name", sorted(m.split(".")[1] for m in MOVED_MODULES))
def test_old_module_paths_are_the_new_modules(name):
    import importlib

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        old = importlib.import_module(f"tagmap.{name}")
    new = importlib.import_module(f"tagmap.mapdir.{name}")
    assert old is new  # one module under two names: monkeypatching one patches the other
    assert any(issubclass(w.category, DeprecationWarning) and f"tagmap.mapdir.{name}" in str(w.message) for w in caught)


def test_old_paths_in_a_fresh_process_as_the_docs_write_them():
    code = (
        "import warnings; warnings.simplefilter('error', DeprecationWarning)\n"
        "import tagmap\n"
        "warnings.simplefilter('ignore', DeprecationWarning)\n"
        "from tagmap.publish import publish_map\n"
        "from tagmap import artifacts\n"
        "import tagmap.workspace\n"
        "import tagmap.mapdir.publish, tagmap.mapdir.workspace, tagmap.mapdir.hashing\n"
        "assert publish_map is tagmap.mapdir.publish.publish_map\n"
        "assert tagmap.workspace.foreign_entries is tagmap.mapdir.workspace.foreign_entries\n"
        "assert tagmap.hashing.STAGE_FORMAT_VERSION == tagmap.mapdir.hashing.STAGE_FORMAT_VERSION\n"
        "assert artifacts.load_map\n"
        "import sys; assert 'tagmap.stages' not in sys.modules, 'the aliases pull in the stages'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        import tagmap

        _ = tagmap.nonsense


def _temporary(folder: Path, final: str, pid: int, *, folder_kind: bool = False) -> Path:
    p = folder / f".{final}.tmp-{HOST}-{pid}-abc123"
    p.mkdir() if folder_kind else p.write_text("x")
    return p


def test_remove_temporaries_removes_only_dead_processes_temporaries_here(tmp_path):
    dead, live = _dead_pid(), os.getpid()
    gone_file = _temporary(tmp_path, "tags.parquet", dead)
    gone_dir = _temporary(tmp_path, "sparse", dead, folder_kind=True)
    (gone_dir / "cameras.bin").write_text("x")
    kept_live = _temporary(tmp_path, "tags.parquet", live)
    kept_other_host = tmp_path / f".tags.parquet.tmp-elsewhere.example-{dead}-abc123"
    kept_other_host.write_text("x")
    kept_user = tmp_path / ".notes.tmp"
    kept_user.write_text("mine")
    (tmp_path / "sub").mkdir()
    kept_below = _temporary(tmp_path / "sub", "x.json", dead)
    removed = atomic.remove_temporaries(tmp_path)
    assert sorted(removed) == sorted([gone_file, gone_dir])
    assert not gone_file.exists() and not gone_dir.exists()
    assert kept_live.exists() and kept_other_host.exists() and kept_user.exists() and kept_below.exists()


def test_remove_temporaries_of_named_finals_only(tmp_path):
    dead = _dead_pid()
    ours = _temporary(tmp_path, "manifest.json", dead)
    other = _temporary(tmp_path, "report.json", dead)
    assert atomic.remove_temporaries(tmp_path, ("manifest.json", "tags.parquet")) == [ours]
    assert other.exists()
    assert atomic.remove_temporaries(tmp_path / "missing") == []


def test_remove_temporaries_live_clears_a_folder_this_process_owns(tmp_path):
    (tmp_path / "a").mkdir()
    mine = _temporary(tmp_path / "a", "chunk-0001.json", os.getpid())
    top = tmp_path / ".x.tmp"
    top.write_text("x")
    kept = tmp_path / "a" / "chunk-0000.json"
    kept.write_text("{}")
    assert sorted(atomic.remove_temporaries(tmp_path, live=True)) == sorted([mine, top])
    assert kept.exists()


def test_remove_aside_removes_a_folder_and_leaves_no_temporary(tmp_path):
    d = tmp_path / "stages" / "ingest-0123456789ab"
    d.mkdir(parents=True)
    (d / "stage.json").write_text("{}")
    assert atomic.remove_aside(d)
    assert list((tmp_path / "stages").iterdir()) == []
    assert not atomic.remove_aside(d)  # already gone


def test_a_stage_folder_is_told_by_its_name_and_record(tmp_path):
    stages = tmp_path / "stages"
    stages.mkdir()

    def folder(name: str, record: bool = True) -> Path:
        p = stages / name
        p.mkdir()
        if record:
            (p / "stage.json").write_text(json.dumps({"stage": name.split("-")[0]}))
        return p

    assert workspace.is_stage_entry(folder("ingest-0123456789ab"))
    assert workspace.is_stage_entry(folder("keyframes-0123456789ab"))  # a stage another tagmap has
    assert workspace.is_stage_entry(folder("mesh-0123456789ab.partial", record=False))
    assert not workspace.is_stage_entry(folder("depth-0123456789ab", record=False))  # unfinished, no record
    assert not workspace.is_stage_entry(folder("ingest-short"))
    assert not workspace.is_stage_entry(folder("My-0123456789ab"))
    assert not workspace.is_stage_entry(folder("results-0123456789abcd"))
    (stages / "pose_graph-0123456789ab").write_text("a file")
    assert not workspace.is_stage_entry(stages / "pose_graph-0123456789ab")
