"""Luigi parameters generated from the stage options classes (``tagmap.stages.options``).

Every option becomes one Luigi parameter of the same name (type -> Parameter class, ``help`` ->
description, ``significant=False`` passed through, ``config`` -> ``config_path``); a stage's task
declares the parameters of its own stage and of its transitive upstream stages
(:func:`stage_parameters`), so its identity is exactly what its output depends on.

The commented ``[BuildTagMap]`` section of luigi.cfg and the parameter table of docs/pipeline.md
are generated from the same classes (``pipeline.docs``).
"""

from __future__ import annotations

from typing import Any

import luigi

from tagmap.errors import TagmapError
from tagmap.options import OptionField, Options
from tagmap.stages import STAGES, upstream_closure
from tagmap.stages.options import STAGE_OPTIONS, option_names

EXPLICIT = luigi.BoolParameter.EXPLICIT_PARSING
IMPLICIT = luigi.BoolParameter.IMPLICIT_PARSING


def luigi_parameter(f: OptionField) -> luigi.Parameter:
    """The Luigi parameter of one option."""
    kw: dict[str, Any] = {"description": f.help, "significant": f.significant}
    if f.config is not None:
        kw["config_path"] = {"section": f.config[0], "name": f.config[1]}
    choices = f.choice_values()
    if f.kind == "bool":
        # a flag that is on by default takes a value (--depth-filter false); one that is off is a switch
        return luigi.BoolParameter(default=f.default, parsing=EXPLICIT if f.default else IMPLICIT, **kw)
    if choices is not None:
        # a plain parameter: the options class checks the value when the stage runs, one line
        # naming the flag and the choices (Luigi's ChoiceParameter would print a traceback)
        kw["description"] = f"{f.help} (one of {', '.join(choices)})"
    if f.kind == "floats":  # "0.05,0.10" on the command line; parsed by the options class
        return luigi.Parameter(default=f.format(f.default), **kw)
    if f.unset_words:  # "--scale auto" or a number: text, parsed (one line on a bad value) by the options class
        return luigi.OptionalParameter(default=None if f.default is None else f.format(f.default), **kw)
    table = {
        ("int", False): luigi.IntParameter,
        ("int", True): luigi.OptionalIntParameter,
        ("float", False): luigi.FloatParameter,
        ("float", True): luigi.OptionalFloatParameter,
        ("str", False): luigi.Parameter,
        ("str", True): luigi.OptionalStrParameter,
    }
    return table[(f.kind, f.optional)](default=f.default, **kw)


def _all_parameters() -> dict[str, luigi.Parameter]:
    params: dict[str, luigi.Parameter] = {}
    for cls in STAGE_OPTIONS.values():
        for f in cls.option_fields():
            if f.name not in params:  # far_cap_m: one parameter for the depth stage and localization
                params[f.name] = luigi_parameter(f)
    return params


PARAMETERS = _all_parameters()


def stage_parameters(stage: str | None = None) -> type:
    """A mixin class holding the parameters of ``stage`` and every stage upstream of it
    (``None``: all stages)."""
    stages = STAGES if stage is None else upstream_closure(stage)
    names = option_names(stages)
    title = "All" if stage is None else stage.title().replace("_", "")
    return type(f"{title}StageParameters", (), {n: PARAMETERS[n] for n in names})


def options_from_task(task: luigi.Task, stage: str) -> Options | TagmapError:
    """The stage's options object from a task's parameter values, or the error (one line) that
    building it raised: the hash then covers the error and the stage reports it when it runs."""
    cls = STAGE_OPTIONS[stage]
    try:
        return cls.from_dict({f.name: getattr(task, f.name) for f in cls.option_fields()})
    except TagmapError as exc:
        return exc
