"""The import structure of the library (docs/architecture.md, "Localization engines" and "The map
directory package"): in tagmap.localization no import cycle, no private name imported across
modules, engines that do not know each other, and a library that never imports its tests; in
tagmap.mapdir no cycle and nothing imported from the stages, drivers or CLI above it; in the whole
library no new cycle, and no import of the module paths that moved into tagmap.mapdir. Every
import counts, at module level or inside a function (a lazy import is still a dependency), and
``from package import module`` counts the package too (its ``__init__`` runs first)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tagmap import MOVED_MODULES

REPO = Path(__file__).resolve().parents[1]
LOCALIZATION = REPO / "tagmap" / "localization"
# the grid engine's modules and the modules every engine may use; the API module drives engines
GRID_ENGINE = {"fast", "fast_clustering", "fast_peaks", "index"}
API = "proposals"


def _module_name(path: Path, root: Path, package: str) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join([package, *parts])


def import_graph(root: Path, package: str) -> tuple[dict[str, set[str]], list[str]]:
    """(module -> the package's modules it imports, the private names imported across modules as
    'importer: module.name' lines) of the package ``package`` whose folder is ``root``."""
    paths = sorted(root.rglob("*.py"))
    modules = {_module_name(p, root, package): p for p in paths}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    private: list[str] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        aliases: dict[str, str] = {}  # local name -> a package module imported under it
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in modules:
                        edges[name].add(a.name)
                        aliases[a.asname or a.name] = a.name
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module not in modules:
                    continue
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in modules:  # from package import submodule
                        edges[name].add(sub)
                        if not name.startswith(node.module + "."):  # runs the package's __init__ first
                            edges[name].add(node.module)
                        aliases[a.asname or a.name] = sub
                        continue
                    edges[name].add(node.module)
                    if a.name.startswith("_") and node.module != name:
                        private.append(f"{name}: {node.module}.{a.name}")
        for node in ast.walk(tree):  # module._private through an imported module
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                private.append(f"{name}: {aliases[node.value.id]}.{node.attr}")
        edges[name].discard(name)
    return edges, private


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_localization_has_no_import_cycle_and_no_private_import_across_modules():
    edges, private = import_graph(LOCALIZATION, "tagmap.localization")
    assert len(edges) >= 10
    assert not cycles(edges), f"import cycles in tagmap/localization: {cycles(edges)}"
    assert not private, f"private names imported across modules: {private}"


def test_engines_do_not_know_each_other_nor_the_api_nor_the_tests():
    edges, _ = import_graph(LOCALIZATION, "tagmap.localization")
    pkg = "tagmap.localization."
    for m in GRID_ENGINE | {"engine", "grid", "frusta", "clustering", "options"}:
        assert pkg + API not in edges[pkg + m], f"{m} imports the API module ({API}): engines must not know it"
    for m in ("engine", "grid", "frusta", "clustering", "options"):
        grid_engine = {pkg + g for g in GRID_ENGINE}
        assert not edges[pkg + m] & grid_engine, f"{m} (shared by every engine) imports the grid engine"
    # no library module imports the tests (the reference engine lives there)
    for path in sorted((REPO / "tagmap").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.split(".")[0] == "tests" for n in names), f"{path} imports the tests"


def test_the_checker_finds_a_cycle_and_a_private_import(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import _helper\n")
    (pkg / "b.py").write_text("def f():\n    import pkg.c as c\n    return c._x\n")
    (pkg / "c.py").write_text("def g():\n    from pkg import a\n")
    edges, private = import_graph(pkg, "pkg")
    assert cycles(edges) == [["pkg.a", "pkg.b", "pkg.c"]]
    assert sorted(private) == ["pkg.a: pkg.b._helper", "pkg.b: pkg.c._x"]


# --- the whole library and the map directory package (docs/architecture.md, "The map directory package")
LIBRARY = REPO / "tagmap"
MAPDIR = LIBRARY / "mapdir"
OLD_PATHS = set(MOVED_MODULES)  # tagmap.<module> -> tagmap.mapdir.<module>: deprecated aliases
ABOVE_MAPDIR = ("tagmap.stages", "tagmap.cli", "tagmap.driver", "pipeline", "luigi")
# the cycles other parts of issue 19 still have to break; a new one fails the test below
REMAINING_CYCLES = [
    ["tagmap.llm", "tagmap.llm.api", "tagmap.tools"],
    ["tagmap.models", "tagmap.models.registry", "tagmap.taggers.ram", "tagmap.taggers.ram.tagger"],
    ["tagmap.stages.options", "tagmap.stages.tagging"],
    ["tagmap.viz.export", "tagmap.viz.gltf"],
]


def _imported_names(path: Path) -> list[str]:
    """Every module name ``path`` imports, at module level or inside a function."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names += [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
    return names


def test_mapdir_has_no_import_cycle_and_imports_nothing_above_it():
    edges, private = import_graph(MAPDIR, "tagmap.mapdir")
    assert len(edges) >= 10
    assert not cycles(edges), f"import cycles in tagmap/mapdir: {cycles(edges)}"
    assert not private, f"private names imported across modules: {private}"
    for path in sorted(MAPDIR.rglob("*.py")):
        up = [n for n in _imported_names(path) if any(n == a or n.startswith(a + ".") for a in ABOVE_MAPDIR)]
        assert not up, f"{path.relative_to(REPO)} imports {up}: the map directory package sits below them"


def test_the_library_gains_no_import_cycle():
    edges, _ = import_graph(LIBRARY, "tagmap")
    new = [c for c in cycles(edges) if c not in REMAINING_CYCLES]
    assert not new, f"new import cycles in tagmap/: {new}"


@pytest.mark.xfail(strict=True, reason=f"cycles left to later parts of issue 19: {REMAINING_CYCLES}")
def test_the_library_has_no_import_cycle():
    edges, _ = import_graph(LIBRARY, "tagmap")
    assert cycles(edges) == []


def test_nothing_imports_the_old_module_paths():
    found = []
    for top in ("tagmap", "pipeline", "tests", "benchmarks", "data"):
        for path in sorted((REPO / top).rglob("*.py")):
            if path in (LIBRARY / "__init__.py", REPO / "tests" / "test_mapdir.py"):
                continue  # the compatibility finder and its test
            names = _imported_names(path)
            found += [f"{path.relative_to(REPO)}: {n}" for n in names if ".".join(n.split(".")[:2]) in OLD_PATHS]
    assert not found, f"imports of the old paths (import tagmap.mapdir.<module>): {found}"
