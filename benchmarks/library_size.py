"""The size of the library `tagmap/`: lines, files, the largest function, and the import cycles
(issue 19's closing note: before and after). Read from the git object store, so any commit can be
measured without a checkout; the working tree when no revision is given.

    .venv/bin/python benchmarks/library_size.py [--rev main] [--rev HEAD] [--top 5] [--only REGEX] [--quick]

``--only OUT`` restricts the figures to the modules that write and check OUT, before the move
(``tagmap/{artifacts,integrity,...}.py``) and after it (``tagmap/mapdir/``).

"lines" are all lines of the library's .py files, "code lines" those that are neither blank nor
a comment; a function's size is its lines from ``def`` to its last line (nested functions count
inside their parent and again on their own). Import cycles are counted the way
tests/test_import_structure.py counts them (every import, lazy ones too).
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_import_structure import cycles, import_graph  # noqa: E402


def library_files(rev: str | None) -> dict[str, str]:
    """path -> text of every ``tagmap/**/*.py`` at ``rev`` (None: the working tree)."""
    if rev is None:
        return {str(p.relative_to(REPO)): p.read_text() for p in sorted((REPO / "tagmap").rglob("*.py"))}
    names = subprocess.run(
        ["git", "ls-tree", "-r", "--name-only", rev, "tagmap/"], cwd=REPO, check=True, capture_output=True, text=True
    ).stdout.split()
    out = {}
    for name in names:
        if name.endswith(".py"):
            blob = subprocess.run(["git", "show", f"{rev}:{name}"], cwd=REPO, check=True, capture_output=True)
            out[name] = blob.stdout.decode()
    return out


def import_cycles(files: dict[str, str]) -> list[list[str]]:
    """The import cycles of these files, by the rule of tests/test_import_structure.py."""
    with tempfile.TemporaryDirectory() as tmp:
        for path, text in files.items():
            (Path(tmp) / path).parent.mkdir(parents=True, exist_ok=True)
            (Path(tmp) / path).write_text(text)
        return cycles(import_graph(Path(tmp) / "tagmap", "tagmap")[0])


OUT_MODULES = (
    r"tagmap/(mapdir/.*|(artifacts|artifact_checks|atomic|buildlock|cleanup|hashing|integrity|publish|workspace)\.py)"
)


def measure(rev: str | None, top: int, only: str | None = None) -> dict:
    files = library_files(rev)
    if only:
        pattern = re.compile(OUT_MODULES if only == "OUT" else only)
        files = {p: t for p, t in files.items() if pattern.fullmatch(p)}
    lines = code = 0
    functions: list[tuple[int, str]] = []
    for path, text in files.items():
        rows = text.splitlines()
        lines += len(rows)
        code += sum(1 for r in rows if r.strip() and not r.strip().startswith("#"))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                functions.append((node.end_lineno - node.lineno + 1, f"{path}:{node.lineno} {node.name}"))
    functions.sort(reverse=True)
    return {
        "rev": rev or "working tree",
        "files": len(files),
        "lines": lines,
        "code_lines": code,
        "largest": functions[:top],
        "functions": len(functions),
        "cycles": import_cycles(files),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", action="append", help="a git revision (repeatable); default the working tree")
    ap.add_argument("--top", type=int, default=3, help="how many of the largest functions to list")
    ap.add_argument("--only", help="a regular expression of the paths to count, or OUT (the OUT modules)")
    ap.add_argument("--quick", action="store_true", help="accepted for run_all.py; this is always quick")
    args = ap.parse_args(argv)
    for rev in args.rev or [None]:
        m = measure(rev, args.top, args.only)
        print(
            f"{m['rev']}: {m['files']} files, {m['lines']} lines ({m['code_lines']} code), "
            f"{m['functions']} functions, {len(m['cycles'])} cycles"
        )
        for size, where in m["largest"]:
            print(f"  {size:4d} lines  {where}")
        for c in m["cycles"]:
            print(f"  cycle: {' -> '.join(c)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
