"""Command-line flags generated from an options class (``tagmap.options``).

``add_options(parser, LocalizationOptions)`` adds one flag per field, named like the pipeline's
Luigi parameter (``--voxel-size-m``), with the field's help and default; older spellings
(``--voxel-size``) stay accepted as hidden aliases. ``options_from_args`` builds the validated
options object back from the parsed namespace.

An options class with ``PRESETS`` (``LocalizationOptions``: ``default``, ``paper``) also gets
``--preset NAME``: the preset's values, under any flag given explicitly. The flags' argparse
defaults are left unset (``SUPPRESS``) so that explicit flags can be told apart; the options class
supplies the defaults. Grouped options (``GroupedOptions``) get one help section per group;
experimental options, experimental choices and hidden presets are accepted but left out of the
help (docs/localization.md, "Experimental modes").
"""

from __future__ import annotations

import argparse
from typing import Any

_TYPES = {"int": int, "float": float, "str": str, "floats": str}


def add_options(
    parser: Any,
    options_cls: Any,
    title: str | None = None,
    exclude: tuple[str, ...] = (),
) -> None:
    """Add a flag for every field of ``options_cls`` (in a group titled ``title``, if given; grouped
    options add one section per group after it).

    Flags the user did not pass always stay out of the namespace (the options class, a preset or
    e.g. the map's manifest supplies them: ``given_options``).
    The help shows the options' defaults."""
    group = parser.add_argument_group(title) if title else parser
    presets = getattr(options_cls, "PRESETS", None) or {}
    if presets:
        shown = [p for p in presets if p not in getattr(options_cls, "HIDDEN_PRESETS", ())]
        group.add_argument(
            "--preset",
            choices=list(presets),
            metavar="{" + ",".join(shown) + "}",
            default=None,
            help="start from a named preset (paper: the paper's algorithm as this project ran it before issue 13; "
            "flags given beside it win)",
        )
    sections: dict[str | None, Any] = {}
    for f in options_cls.option_fields():
        if f.name in exclude:
            continue
        if f.group not in sections:
            sections[f.group] = (
                parser.add_argument_group(options_cls.group_help(f.group)) if f.group is not None else group
            )
        _add_flag(sections[f.group], f)


def _add_flag(group: Any, f: Any) -> None:
    """One option's flag (and its hidden older spellings); an experimental option stays out of the
    help, an experimental choice out of the listed choices."""
    kwargs: dict[str, Any] = {"dest": f.name}
    default = f.format(f.default) if f.default is not None else None
    if f.kind == "bool":
        kwargs["action"] = argparse.BooleanOptionalAction if f.default else "store_true"
        shown = f.help
    else:
        kwargs["type"] = _TYPES[f.kind]
        kwargs["metavar"] = f.metavar or f.name.split("_")[-1].upper()
        choices = f.choice_values()
        if choices is not None:
            kwargs["choices"] = list(choices)
            kwargs["metavar"] = "{" + ",".join(f.visible_choices()) + "}"
        shown = f"{f.help} (default {default})" if default is not None else f.help
    kwargs["default"] = argparse.SUPPRESS  # the options class has the default (explicit flags stand out)
    group.add_argument(f.flag, help=argparse.SUPPRESS if f.experimental else shown, **kwargs)
    for alias in f.aliases:  # older spellings keep working, out of the help
        alias_kwargs = {k: v for k, v in kwargs.items() if k != "metavar"}
        group.add_argument(alias, help=argparse.SUPPRESS, **alias_kwargs)


def experimental_note(options: Any, preset: str | None) -> str | None:
    """One line naming the experimental modes ``options`` use, unless ``preset`` is ``experimental``
    (the user said so); None when there are none."""
    if preset == "experimental":
        return None
    used = [f"{f.flag} {f.format(getattr(options, f.name))}" for f in options.experimental_in_use()]
    if not used:
        return None
    return (
        f"tagmap: note: {', '.join(used)}: experimental (measured and lost: docs/localization.md, "
        '"Experimental modes"); --preset experimental says you mean it'
    )


def given_options(options_cls: Any, args: argparse.Namespace) -> dict[str, Any]:
    """The options the user passed (flags not given stay out of the namespace)."""
    return {f.name: getattr(args, f.name) for f in options_cls.option_fields() if hasattr(args, f.name)}


def options_from_args(options_cls: Any, args: argparse.Namespace, **overrides: Any) -> Any:
    """The options object of the parsed flags (validated: one InputError line for a bad value):
    the class defaults, under the ``--preset``'s values, under the flags given."""
    preset = getattr(args, "preset", None)
    values = dict(options_cls.PRESETS[preset]) if preset else {}
    values.update({f.name: getattr(args, f.name) for f in options_cls.option_fields() if hasattr(args, f.name)})
    values.update(overrides)
    return options_cls.from_dict(values)
