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
    presets: bool = True,
    bool_values: bool = False,
) -> None:
    """Add a flag for every field of ``options_cls`` (in a group titled ``title``, if given; grouped
    options add one section per group after it), and ``--preset`` when the class has presets
    (unless ``presets`` is false). With ``bool_values`` an option that is on by default also
    takes Luigi's spelling, ``--NAME false``, beside ``--no-NAME``.

    Flags the user did not pass always stay out of the namespace (the options class, a preset or
    e.g. the map's manifest supplies them: ``given_options``).
    The help shows the options' defaults."""
    group = parser.add_argument_group(title) if title else parser
    named = (getattr(options_cls, "PRESETS", None) or {}) if presets else {}
    if named:
        shown = [p for p in named if p not in getattr(options_cls, "HIDDEN_PRESETS", ())]
        group.add_argument(
            "--preset",
            choices=list(named),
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
        _add_flag(sections[f.group], f, bool_values)


class _OnOffFlag(argparse.Action):
    """An option on by default, as Luigi spells it: ``--NAME`` or ``--NAME true|false`` (``_add_flag``
    adds ``--no-NAME`` beside it)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        kwargs.pop("metavar", None)
        super().__init__(option_strings, dest, nargs="?", metavar="true|false", **kwargs)

    def __call__(self, parser: Any, namespace: Any, values: Any, option_string: str | None = None) -> None:
        text = "true" if values is None else str(values).strip().lower()
        if text not in ("true", "false", "1", "0", "yes", "no"):
            parser.error(f"argument {option_string}: expected true or false, got {values!r}")
        setattr(namespace, self.dest, text in ("true", "1", "yes"))


def _add_flag(group: Any, f: Any, bool_values: bool = False) -> None:
    """One option's flag (and its hidden older spellings); an experimental option stays out of the
    help, an experimental choice out of the listed choices."""
    kwargs: dict[str, Any] = {"dest": f.name}
    default = f.format(f.default) if f.default is not None else None
    if f.kind == "bool":
        on_off = _OnOffFlag if bool_values else argparse.BooleanOptionalAction
        kwargs["action"] = on_off if f.default else "store_true"
        shown = f"{f.help} (default on)" if f.default else f.help
        if bool_values and f.default:
            shown = f"{f.help} (default on; --no-{f.flag[2:]} = false)"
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
    if kwargs.get("action") is _OnOffFlag:
        group.add_argument(
            f"--no-{f.flag[2:]}", dest=f.name, action="store_false", default=argparse.SUPPRESS, help=argparse.SUPPRESS
        )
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


def add_flag(parser: Any, flag: str, *old: str, required: bool = False, **kwargs: Any) -> argparse.Action:
    """A hand-written flag whose older spellings ``old`` stay accepted, hidden from ``--help``
    (the command-line conventions came after them: docs/architecture.md, "Command line").

    ``dest`` defaults to the flag's name (pass it for a short flag: ``add_flag(p, "-o", "--output",
    dest="output")``). A required flag is required in one of its spellings; two spellings of one
    flag given together are refused."""
    kwargs.setdefault("dest", flag.lstrip("-").replace("-", "_"))
    target = parser.add_mutually_exclusive_group(required=required) if old else parser
    if required and not old:
        kwargs["required"] = True
    action = target.add_argument(flag, **kwargs)
    hidden = {k: v for k, v in kwargs.items() if k not in ("metavar", "help", "default")}
    for spelling in old:
        target.add_argument(spelling, help=argparse.SUPPRESS, default=argparse.SUPPRESS, **hidden)
    return action


def add_out_dir(parser: Any, help: str, metavar: str = "OUT_DIR") -> None:
    """The folder a command makes, as its last operand or as ``--out-dir`` (the Luigi parameter's
    name); ``out_dir_of`` reads it back (one of the two is required)."""
    parser.add_argument("out_positional", metavar=metavar, nargs="?", help=f"{help} (or --out-dir {metavar})")
    parser.add_argument("--out-dir", dest="out_flag", metavar=metavar, help=argparse.SUPPRESS)


def out_dir_of(args: argparse.Namespace, metavar: str = "OUT_DIR") -> str:
    """The folder of ``add_out_dir``: the operand or ``--out-dir``, exactly one of them."""
    from tagmap.errors import InputError

    given = [v for v in (args.out_positional, args.out_flag) if v is not None]
    if len(given) != 1:
        raise InputError(
            f"give the output folder once: {metavar} or --out-dir {metavar}"
            + (f" (got {given[0]!r} and {given[1]!r})" if given else "")
        )
    return str(given[0])


MAP_DIR_HELP = "map directory (viewpoints.parquet + tags.parquet)"


def add_map_dir(parser: Any, metavar: str = "MAP_DIR", help: str = MAP_DIR_HELP) -> None:
    """The map directory a command reads, as its first operand ``map_dir``."""
    parser.add_argument("map_dir", metavar=metavar, help=help)


def add_output_file(parser: Any, metavar: str, help: str, **kwargs: Any) -> None:
    """The file a command writes: ``-o FILE``, with ``--output`` as its hidden long spelling
    (``default=`` or ``required=True`` as the command needs)."""
    add_flag(parser, "-o", "--output", dest="output", metavar=metavar, help=help, **kwargs)


def add_ask_path(parser: Any, verb: str = "draw") -> None:
    """``--path ASK_JSON``: the goal and path of a ``tagmap ask --json`` answer, to show beside the map."""
    parser.add_argument("--path", metavar="ASK_JSON", help=f"{verb} the goal and path of `tagmap ask --json` output")


def add_command(subparsers: Any, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """A subcommand whose description and epilog print as written (line breaks and examples kept)."""
    return subparsers.add_parser(name, formatter_class=argparse.RawDescriptionHelpFormatter, **kwargs)
