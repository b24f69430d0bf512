"""The import structure of the library (docs/architecture.md): in tagmap.localization no import
cycle, no private name imported across modules, engines that do not know each other, and a library
that never imports its tests; in tagmap.mapdir (the map directory package) no cycle and nothing
imported from the layers above it; in the whole library no import into the layers above the domain
library, no cycle beyond those being removed, and no import of the module paths that moved into
tagmap.mapdir. Every import counts, at module level or inside a function (a lazy import is still a
dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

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


# --- the whole library (docs/architecture.md, "Layers") -------------------------------------------
# The layers above the domain library: the stages, the drivers (the plain driver, the demo program,
# the Luigi package) and the command line. The domain library imports none of them.
UPPER_LAYERS = (
    "tagmap.stages",
    "tagmap.driver",
    "tagmap.demo",
    # the evaluation's drivers: they build maps with the pipeline's options (BuildOptions)
    "tagmap.evaluation.mapping",
    "tagmap.evaluation.ablations",
    "tagmap.evaluation.memory",
    "tagmap.cli",
    "tagmap.__main__",
    "pipeline",
)
# Upward imports and cycles that other branches are removing now; the integrator empties these
# lists when they land. A new entry is a defect: move the code down or pass what is needed instead.
# ``from package import submodule`` is an edge to the submodule (as in ``import_graph``): tools's
# ``from tagmap.llm import baseline`` is not the cycle llm -> llm.api -> tools -> llm.
ALLOWED_UPWARD: dict[str, str] = {}
ALLOWED_CYCLES: dict[tuple[str, ...], str] = {}


def _in_layer(module: str, layer: str) -> bool:
    return module == layer or module.startswith(layer + ".")


def is_upper_layer(module: str) -> bool:
    return any(_in_layer(module, layer) for layer in UPPER_LAYERS)


def absolute_imports(path: Path, module: str) -> set[str]:
    """Every module name ``path`` (module ``module``) imports, relative imports made absolute, at
    module level or inside a function."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # from package import submodule
    return names


def upward_imports(root: Path, package: str = "tagmap") -> list[str]:
    """'importer -> upper layer' for each import of a domain module into the layers above it."""
    found = set()
    for path in sorted(root.rglob("*.py")):
        module = _module_name(path, root, package)
        if is_upper_layer(module):
            continue
        for name in absolute_imports(path, module):
            for layer in UPPER_LAYERS:
                if _in_layer(name, layer):
                    found.add(f"{module} -> {layer}")
    return sorted(found)


def test_the_domain_library_imports_nothing_from_the_stages_the_drivers_or_the_cli():
    found = upward_imports(REPO / "tagmap")
    new = [f for f in found if f not in ALLOWED_UPWARD]
    assert not new, f"imports from the domain library into the layers above it (docs/architecture.md): {new}"
    stale = sorted(set(ALLOWED_UPWARD) - set(found))
    assert not stale, f"gone: remove from ALLOWED_UPWARD: {stale}"


def test_the_library_has_no_import_cycle_beyond_those_being_removed():
    edges, _ = import_graph(REPO / "tagmap", "tagmap")
    assert len(edges) > 150
    found = [tuple(c) for c in cycles(edges)]
    new = [c for c in found if c not in ALLOWED_CYCLES]
    assert not new, f"import cycles in tagmap/ (every import counts, lazy ones too): {new}"
    stale = sorted(set(ALLOWED_CYCLES) - set(found))
    assert not stale, f"gone: remove from ALLOWED_CYCLES: {stale}"


def test_the_layer_checker_finds_an_upward_import(tmp_path):
    pkg = tmp_path / "tagmap"
    (pkg / "stages").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "stages" / "__init__.py").write_text("from tagmap import low\n")  # downward: fine
    (pkg / "low.py").write_text("def f():\n    from .stages import options\n")  # lazy and relative: found
    (pkg / "sub").mkdir()
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "deep.py").write_text("import pipeline.tasks\nfrom ..cli import main\n")
    assert upward_imports(pkg) == [
        "tagmap.low -> tagmap.stages",
        "tagmap.sub.deep -> pipeline",
        "tagmap.sub.deep -> tagmap.cli",
    ]


# --- the map directory package (docs/architecture.md, "The map directory package") -----------------
MAPDIR = REPO / "tagmap" / "mapdir"
OLD_PATHS = set(MOVED_MODULES)  # tagmap.<module> -> tagmap.mapdir.<module>: deprecated aliases


def test_mapdir_has_no_import_cycle_and_imports_nothing_above_it():
    edges, private = import_graph(MAPDIR, "tagmap.mapdir")
    assert len(edges) >= 10
    assert not cycles(edges), f"import cycles in tagmap/mapdir: {cycles(edges)}"
    assert not private, f"private names imported across modules: {private}"
    for path in sorted(MAPDIR.rglob("*.py")):
        module = _module_name(path, MAPDIR, "tagmap.mapdir")
        up = sorted(n for n in absolute_imports(path, module) if is_upper_layer(n) or n.split(".")[0] == "luigi")
        assert not up, f"{module} imports {up}: the map directory package sits below them"


def test_nothing_imports_the_old_module_paths():
    found = []
    for top in ("tagmap", "pipeline", "tests", "benchmarks", "data"):
        for path in sorted((REPO / top).rglob("*.py")):
            if path in (REPO / "tagmap" / "__init__.py", REPO / "tests" / "test_mapdir.py"):
                continue  # the compatibility finder and its test
            names = absolute_imports(path, _module_name(path, REPO, "").lstrip("."))
            found += [
                f"{path.relative_to(REPO)}: {n}" for n in sorted(names) if ".".join(n.split(".")[:2]) in OLD_PATHS
            ]
    assert not found, f"imports of the old paths (import tagmap.mapdir.<module>): {found}"
