"""Short Luigi log lines (issue 19): a task prints its family, scene, OUT and its own stage's
non-default significant options in at most 300 characters, while its task id, which Luigi builds
from every significant parameter, stays what it was."""

from __future__ import annotations

import logging
import re

import luigi
import pytest

import pipeline
from pipeline.tasks import STAGE_TASKS
from tagmap.stages import STAGES, upstream_closure
from tagmap.stages.options import STAGE_OPTIONS

LOG_LINE_CHARS = 300  # issue 19: "at most about 300 characters" (pipeline.reporting.LOG_LINE_CHARS)
SCENE = "/data/scans/" + "a-rather-long-scene-folder-name/" * 3 + "kitchen"
OUT = "/data/maps/kitchen-map"
TASKS = [pipeline.BuildTagMap, *(STAGE_TASKS[s] for s in STAGES)]


def _significant_options(stages) -> set[str]:
    return {f.name for s in stages for f in STAGE_OPTIONS[s].option_fields() if f.significant}


@pytest.mark.parametrize("cls", TASKS, ids=lambda c: c.__name__)
def test_a_task_prints_short_and_keeps_its_task_id(cls):
    task = cls(scene_dir=SCENE, out_dir=OUT)
    line = str(task)
    assert len(line) <= LOG_LINE_CHARS and line == repr(task)
    assert line.startswith(f"{task.get_task_family()}(") and "kitchen" in line and OUT in line
    assert task.task_id.rsplit("_", 1)[-1] in line
    # the id is Luigi's, from every significant parameter, and no option was made insignificant
    params = task.to_str_params(only_significant=True)
    assert task.task_id == luigi.task.task_id_str(task.get_task_family(), params)
    stages = STAGES if cls is pipeline.BuildTagMap else upstream_closure(cls.stage)
    assert set(params) == {"scene_dir", "out_dir"} | _significant_options(stages)


def test_the_line_names_only_this_stages_options_that_differ_from_the_defaults():
    kw = {"scene_dir": SCENE, "out_dir": OUT, "tagger": "labels", "min_depth_m": 0.8, "tagger_threads": 1}
    tagging = str(STAGE_TASKS["tagging"](**kw))  # the depth stage's min_depth_m is upstream: in its id, not its line
    assert "tagger=labels" in tagging and "min_depth_m" not in tagging and "tagger_threads" not in tagging
    assert "min_depth_m=0.8" in str(STAGE_TASKS["depth"](scene_dir=SCENE, out_dir=OUT, min_depth_m=0.8))
    assert "graph_radius_m=3.0" in str(STAGE_TASKS["pose_graph"](scene_dir=SCENE, out_dir=OUT, graph_radius_m=3.0))
    assert "tagger" not in str(STAGE_TASKS["ingest"](scene_dir=SCENE, out_dir=OUT))
    everything = {f.name: f for s in STAGES for f in STAGE_OPTIONS[s].option_fields()}
    changed = {n: 7 for n, f in everything.items() if f.kind == "int" and f.significant and f.choices is None}
    many = pipeline.BuildTagMap(scene_dir=SCENE, out_dir=OUT, **changed)
    assert len(str(many)) <= LOG_LINE_CHARS and "more" in str(many)  # cut, and says so


def test_luigi_log_lines_are_short(tmp_path, caplog):
    empty = tmp_path / "empty"
    empty.mkdir()
    task = pipeline.BuildTagMap(scene_dir=str(empty), out_dir=str(tmp_path / "out"), tagger="labels")
    with caplog.at_level(logging.INFO, logger="luigi-interface"):
        luigi.build([task], local_scheduler=True, log_level="INFO")
    lines = [m for m in (r.getMessage() for r in caplog.records) if "tagmap.Ingest(" in m and "Worker" in m]
    assert any("running" in line for line in lines)
    for line in lines:  # the task as printed, from its family to its id
        printed = re.search(r"tagmap\.Ingest\(.*?; id [0-9a-f]+\)", line)
        assert printed and len(printed.group(0)) <= LOG_LINE_CHARS
