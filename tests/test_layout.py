"""The shape of the code (docs/architecture.md): the library knows nothing of Luigi, no library file
is over 600 lines, every stage module has the same contract and one Luigi task."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

import pipeline
from tagmap.stages import STAGES, UPSTREAM, stage_module
from tagmap.stages.options import STAGE_OPTIONS

REPO = Path(__file__).resolve().parents[1]
LIBRARY = sorted((REPO / "tagmap").rglob("*.py"))


@pytest.mark.parametrize("path", LIBRARY, ids=lambda p: str(p.relative_to(REPO)))
def test_the_library_does_not_import_luigi_and_stays_small(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        assert not any(n.split(".")[0] in ("luigi", "pipeline") for n in names), f"{path} imports {names}"
    assert len(path.read_text().splitlines()) <= 600, f"{path}: over 600 lines; split it by concept"


@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_module_has_the_contract_and_one_task(stage):
    module = stage_module(stage)
    assert UPSTREAM[stage] == module.UPSTREAM
    run = inspect.signature(module.run)
    assert list(run.parameters) == ["options", "inputs", "out_dir", "context"]
    assert list(inspect.signature(module.read).parameters) == ["stage_dir"]
    assert "stage_dir" in module.Outputs.__dataclass_fields__ and "summary" in module.Outputs.__dataclass_fields__
    assert stage == STAGE_OPTIONS[stage].STAGE
    tasks = [t for t in vars(pipeline.tasks).values() if isinstance(t, type) and getattr(t, "stage", None) == stage]
    # one task per stage; an old task name stays as a subclass of it (tagmap.DepthFilter of Depth)
    own = [t for t in tasks if not any(issubclass(t, o) and t is not o for o in tasks)]
    assert len(own) == 1 and own[0].__module__ == "pipeline.tasks" and pipeline.tasks.STAGE_TASKS[stage] is own[0]
