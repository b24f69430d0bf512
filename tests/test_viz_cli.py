"""The viewer's subcommands: help with a description and an example, and no heavy import when
the parser is built (plotly, matplotlib, numpy, rerun, trimesh load only when a command runs)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

COMMANDS = ("view", "topdown", "export", "find", "catalog")
HEAVY = ("plotly", "matplotlib", "numpy", "pyarrow", "rerun", "trimesh", "open3d", "PIL")


def test_registering_the_commands_imports_only_the_standard_library():
    code = (
        "import argparse, importlib, json, sys\n"
        "p = argparse.ArgumentParser(); sub = p.add_subparsers()\n"
        f"for name in {COMMANDS!r}:\n"
        "    importlib.import_module('tagmap.cli.' + name).register(sub)\n"
        f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []


@pytest.mark.parametrize("command", COMMANDS)
def test_help_has_a_description_and_an_example(command, capsys):
    from tagmap.cli import main

    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "example:" in text and f"tagmap {command}" in text
