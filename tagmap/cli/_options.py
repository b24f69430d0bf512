"""Command-line flags generated from an options class (``tagmap.options``).

``add_options(parser, LocalizationOptions)`` adds one flag per field, named like the pipeline's
Luigi parameter (``--voxel-size-m``), with the field's help and default; older spellings
(``--voxel-size``) stay accepted as hidden aliases. ``options_from_args`` builds the validated
options object back from the parsed namespace.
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
    *,
    only_given: bool = False,
) -> None:
    """Add a flag for every field of ``options_cls`` (in a group titled ``title``, if given).

    ``only_given``: flags the user did not pass stay out of the namespace (their defaults come
    from elsewhere, e.g. the map's manifest); the help still shows the options' defaults."""
    group = parser.add_argument_group(title) if title else parser
    for f in options_cls.option_fields():
        if f.name in exclude:
            continue
        kwargs: dict[str, Any] = {"dest": f.name}
        default = f.format(f.default) if f.default is not None else None
        if f.kind == "bool":
            kwargs["action"] = argparse.BooleanOptionalAction if f.default else "store_true"
            kwargs["default"] = f.default
            shown = f.help
        else:
            kwargs["type"] = _TYPES[f.kind]
            kwargs["default"] = f.default if f.kind != "floats" else default
            kwargs["metavar"] = f.metavar or f.name.split("_")[-1].upper()
            choices = f.choice_values()
            if choices is not None:
                kwargs["choices"] = list(choices)
                kwargs.pop("metavar")
            shown = f"{f.help} (default {default})" if default is not None else f.help
        if only_given:
            kwargs["default"] = argparse.SUPPRESS
        group.add_argument(f.flag, help=shown, **kwargs)
        for alias in f.aliases:  # older spellings keep working, out of the help
            alias_kwargs = {k: v for k, v in kwargs.items() if k != "metavar"}
            alias_kwargs["default"] = argparse.SUPPRESS
            group.add_argument(alias, help=argparse.SUPPRESS, **alias_kwargs)


def given_options(options_cls: Any, args: argparse.Namespace) -> dict[str, Any]:
    """The options the user passed (flags added with ``only_given``)."""
    return {f.name: getattr(args, f.name) for f in options_cls.option_fields() if hasattr(args, f.name)}


def options_from_args(options_cls: Any, args: argparse.Namespace, **overrides: Any) -> Any:
    """The options object of the parsed flags (validated: one InputError line for a bad value)."""
    values = {f.name: getattr(args, f.name) for f in options_cls.option_fields() if hasattr(args, f.name)}
    values.update(overrides)
    return options_cls.from_dict(values)
