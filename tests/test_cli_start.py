"""The CLI starts light: subcommand modules import only the standard library at top level, building
the parser loads no heavy package, `tags` / `info` / `localize` run without torch, open3d,
pycolmap, luigi or matplotlib; every subcommand's help has a description and examples that parse."""

from __future__ import annotations

import ast
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tagmap.cli import build_parser

CLI = Path(__file__).resolve().parents[1] / "tagmap" / "cli"
PARSER_UNIMPORTED = ("torch", "open3d", "luigi", "openai", "mcp", "tokenizers", "plotly", "pycolmap", "matplotlib")
RUN_UNIMPORTED = ("torch", "open3d", "pycolmap", "luigi", "matplotlib")


def _subcommands() -> dict:
    return build_parser()._subparsers._group_actions[0].choices


@pytest.mark.parametrize("module", sorted(p.name for p in CLI.glob("*.py")))
def test_cli_modules_import_only_the_standard_library_at_top_level(module):
    tree = ast.parse((CLI / module).read_text())
    for node in tree.body:
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        for name in names:
            top = name.split(".")[0]
            assert top == "__future__" or top in sys.stdlib_module_names, f"{module}: imports {name} at top level"


def test_building_the_parser_imports_no_heavy_package():
    code = (
        "import json, sys\nfrom tagmap.cli import build_parser\nbuild_parser()\n"
        f"print(json.dumps([m for m in {PARSER_UNIMPORTED!r} if m in sys.modules]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []


def test_tags_info_and_localize_run_without_the_heavy_packages(tmp_path):
    from test_cli_core import small_map

    from tagmap.mapdir import artifacts

    artifacts.save_map(tmp_path / "map", small_map())
    for args in (["tags", "map"], ["info", "map"], ["localize", "map", "mug", "--json"], ["--help"]):
        code = (
            "import json, sys\nfrom tagmap.cli import main\n"
            f"try:\n    rc = main({args!r})\nexcept SystemExit as e:\n    rc = e.code\n"
            f"print(json.dumps([rc, [m for m in {RUN_UNIMPORTED!r} if m in sys.modules]]), file=sys.stderr)\n"
        )
        proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
        rc, loaded = json.loads(proc.stderr.strip().splitlines()[-1])
        assert rc == 0 and loaded == [], (args, rc, loaded, proc.stderr[-2000:])


@pytest.mark.parametrize("command", sorted(_subcommands()))
def test_every_subcommand_has_a_description_and_examples_that_parse(command, capsys):
    sub = _subcommands()[command]
    text = sub.format_help()
    assert sub.description and len(sub.description) > 40, command
    examples = [line.strip() for line in text.splitlines() if re.match(rf"\s+tagmap {re.escape(command)}\b", line)]
    assert "example" in text.lower() and examples, f"tagmap {command} --help shows no example"
    for line in examples:
        for part in re.split(r"\s*(?:&&|\|)\s*", line):
            argv = shlex.split(part, comments=True)
            if argv[:2] != ["tagmap", command]:
                continue
            build_parser().parse_args(argv[1:])  # SystemExit on a broken example


def test_global_quiet_is_not_shadowed_by_generate_scene():
    args = build_parser().parse_args(["-q", "generate-scene", "out"])
    assert args.quiet is True
    assert build_parser().parse_args(["generate-scene", "out", "--quiet"]).quiet is True
    assert build_parser().parse_args(["generate-scene", "out"]).quiet is False
