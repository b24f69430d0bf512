"""Typed options: the machinery behind every stage's settings (one frozen dataclass per stage).

A stage's options class (``tagmap.stages.options``, ``tagmap.localization.options``) is a frozen
``@dataclass`` deriving from :class:`Options` whose fields are declared with :func:`option`:
a default, a one-line ``help``, and whether the setting is ``significant`` (part of the stage
hash: it changes the result) or a run-only setting (threads, progress). Units are in the names
(``voxel_size_m``). Field names are the Luigi parameter names of the pipeline; the command-line
flag is the name with dashes (``--voxel-size-m``) unless ``flag`` says otherwise, and ``aliases``
are older spellings the CLI still accepts, hidden from its help.

From these declarations come the Luigi parameters (``pipeline/params.py``), the argparse flags
(``tagmap/cli/_options.py``), the commented ``luigi.cfg`` section and the parameter table of
docs/pipeline.md (a test fails when those two drift).

Options may be nested (nerfstudio's configs, the authors' ``params["voxel_voting"]``): a
:class:`GroupedOptions` class is made of :func:`group` fields, each an options class of its own.
Its *flat* names (every field of every group) stay the public contract: ``Cls(**flat)``,
``from_dict`` / ``to_dict``, ``hash_dict``, the Luigi parameters and the flags are flat, and
``opts.flat_name`` reads through to the group; ``opts.group.name`` is the nested spelling.
An option declared ``experimental`` (or a choice listed in ``experimental_choices``) is a mode that
was measured and lost: still accepted everywhere, left out of ``--help``.

Modelled on pycolmap's options objects
(``todict``, ``summary``): ``to_dict`` / ``from_dict`` (JSON, validating, unknown keys refused),
``validate`` (one :class:`~tagmap.errors.InputError` line naming the flag and the fix),
``hash_dict`` (significant fields only) and ``summary``.

Only the standard library is imported here: the CLI builds its flags from these classes without
loading numpy.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, TypeVar

from tagmap.errors import InputError

_META = "tagmap_option"
_GROUP = "tagmap_option_group"
KINDS = ("bool", "int", "float", "str", "floats")

T = TypeVar("T", bound="Options")


@dataclasses.dataclass(frozen=True)
class OptionField:
    """What the generators need to know about one option (from the field and its metadata)."""

    name: str
    kind: str  # one of KINDS; "floats" is a tuple of floats, written "0.05,0.1" on command lines
    optional: bool  # None is a valid value ("default: the tagger's / the format's")
    default: Any
    help: str
    significant: bool
    choices: tuple[str, ...] | Callable[[], tuple[str, ...]] | None
    flag: str
    aliases: tuple[str, ...]
    config: tuple[str, str] | None  # Luigi config_path (section, name), e.g. ("tagger", "device")
    minimum: float | None
    exclusive_minimum: float | None
    maximum: float | None
    exclusive_maximum: float | None
    metavar: str | None
    example: Any  # a value to show in luigi.cfg for an option whose default is unset
    experimental: bool = False  # measured and lost: accepted, left out of --help
    experimental_choices: tuple[str, ...] = ()  # choices that are such modes
    group: str | None = None  # the group field of a GroupedOptions class holding this option
    unset_words: tuple[str, ...] = ()  # words meaning "unset" (None) on command lines, e.g. "auto"

    def visible_choices(self) -> tuple[str, ...] | None:
        """The choices ``--help`` lists (the experimental ones left out)."""
        choices = self.choice_values()
        return None if choices is None else tuple(c for c in choices if c not in self.experimental_choices)

    def is_experimental(self, value: Any) -> bool:
        """Whether ``value`` of this option is an experimental mode (an experimental option set to
        something other than its default, or an experimental choice)."""
        return (self.experimental and value != self.default) or value in self.experimental_choices

    def choice_values(self) -> tuple[str, ...] | None:
        if self.choices is None:
            return None
        return tuple(self.choices() if callable(self.choices) else self.choices)

    def format(self, value: Any) -> str:
        """The value as it is written on a command line or in luigi.cfg."""
        if value is None:
            return ""
        if self.kind == "bool":
            return "true" if value else "false"
        if self.kind == "floats":
            return ",".join(f"{float(x):g}" for x in value)
        if self.kind == "float":
            return f"{float(value):g}"
        return str(value)

    def coerce(self, value: Any) -> Any:
        """``value`` (typed, or text from a command line or config file) as this field's type."""
        if isinstance(value, str) and self.optional and value.strip().lower() in self.unset_words:
            return None
        if value is None:
            if self.optional:
                return None
            raise InputError(f"{self.flag}: {self.name} needs a value; pass {self.flag} {self.format(self.default)}")
        try:
            if self.kind == "bool":
                if isinstance(value, str):
                    text = value.strip().lower()
                    if text not in ("true", "false", "1", "0", "yes", "no"):
                        raise ValueError(value)
                    return text in ("true", "1", "yes")
                if not isinstance(value, (bool, int)):
                    raise ValueError(value)
                return bool(value)
            if self.kind == "int":
                if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                    raise ValueError(value)
                return int(value)
            if self.kind == "float":
                if isinstance(value, bool):
                    raise ValueError(value)
                return float(value)
            if self.kind == "floats":
                if self.optional and isinstance(value, str) and not value.strip():
                    return None  # an unset optional list (Luigi's default text "")
                return parse_floats(value, self.flag)
            return str(value)
        except (TypeError, ValueError):
            raise InputError(
                f"{self.flag} {value!r}: {self.name} expects {_KIND_WORDS[self.kind]}; "
                f"pass for example {self.flag} {self.format(self.default) or _KIND_EXAMPLE[self.kind]}"
            ) from None


_KIND_WORDS = {
    "bool": "true or false",
    "int": "a whole number",
    "float": "a number",
    "str": "text",
    "floats": "comma-separated numbers",
}
_KIND_EXAMPLE = {"bool": "true", "int": "1", "float": "1.0", "str": "NAME", "floats": "0.05,0.10"}


def option(
    default: Any,
    help: str,
    *,
    significant: bool = True,
    choices: tuple[str, ...] | Callable[[], tuple[str, ...]] | None = None,
    flag: str | None = None,
    aliases: tuple[str, ...] = (),
    config: tuple[str, str] | None = None,
    minimum: float | None = None,
    exclusive_minimum: float | None = None,
    maximum: float | None = None,
    exclusive_maximum: float | None = None,
    metavar: str | None = None,
    example: Any = None,
    experimental: bool = False,
    experimental_choices: tuple[str, ...] = (),
    unset_words: tuple[str, ...] = (),
) -> Any:
    """A dataclass field of an :class:`Options` class (see the module docstring). ``unset_words``:
    words an optional option also accepts for "unset" (``--scale auto``)."""
    meta = {
        "help": help,
        "significant": significant,
        "choices": choices,
        "flag": flag,
        "aliases": tuple(aliases),
        "config": config,
        "minimum": minimum,
        "exclusive_minimum": exclusive_minimum,
        "maximum": maximum,
        "exclusive_maximum": exclusive_maximum,
        "metavar": metavar,
        "example": example,
        "experimental": experimental,
        "experimental_choices": tuple(experimental_choices),
        "unset_words": tuple(w.lower() for w in unset_words),
    }
    return dataclasses.field(default=default, metadata={_META: meta})


def group(options_cls: type, help: str) -> Any:
    """A field of a :class:`GroupedOptions` class holding a nested options object (default: the
    class's defaults); ``help`` is the group's one-line description (the title of its flags)."""
    return dataclasses.field(default_factory=options_cls, metadata={_GROUP: {"cls": options_cls, "help": help}})


def parse_floats(text: Any, flag: str = "--values") -> tuple[float, ...]:
    """``"0.05,0.10"`` (or a list of numbers) -> ``(0.05, 0.1)``; InputError naming ``flag`` otherwise."""
    try:
        if isinstance(text, str):
            return tuple(float(x) for x in text.replace(" ", "").split(",") if x)
        return tuple(float(x) for x in text)
    except (TypeError, ValueError):
        raise InputError(f"{flag} {text!r}: expected comma-separated numbers, e.g. 0.05,0.10") from None


def _kind_of(annotation: Any) -> tuple[str, bool]:
    optional = False
    args = typing.get_args(annotation)
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        rest = [a for a in args if a is not type(None)]
        optional = len(rest) < len(args)
        if len(rest) != 1:
            raise TypeError(f"option type {annotation}: only X | None unions are supported")
        annotation = rest[0]
    if typing.get_origin(annotation) is tuple:
        return "floats", optional
    kind = {bool: "bool", int: "int", float: "float", str: "str"}.get(annotation)
    if kind is None:
        raise TypeError(f"option type {annotation} is not one of {KINDS}")
    return kind, optional


class Options:
    """Base class of the stage options dataclasses (subclasses are ``@dataclass(frozen=True)``).

    ``STAGE`` names the pipeline stage the options belong to. Subclasses may add cross-field checks
    in ``_problems`` and extra hash values in ``hash_dict``.
    """

    STAGE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in self.option_fields():
            value = getattr(self, f.name)
            coerced = f.coerce(value)
            if coerced is not value:
                object.__setattr__(self, f.name, coerced)
        self.validate()

    # --- description -----------------------------------------------------------------------
    @classmethod
    def option_fields(cls) -> tuple[OptionField, ...]:
        return _option_fields(cls)

    @classmethod
    def option_field(cls, name: str) -> OptionField:
        for f in cls.option_fields():
            if f.name == name:
                return f
        raise KeyError(name)

    # --- conversion --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every option as JSON values (tuples become lists)."""
        return {f.name: _json_value(getattr(self, f.name)) for f in self.option_fields()}

    @classmethod
    def from_dict(cls: type[T], values: Mapping[str, Any], *, ignore_unknown: bool = False) -> T:
        """Options from ``to_dict`` output, a manifest section or Luigi/CLI values (text is parsed).

        An unknown key is refused with a line naming it (``ignore_unknown`` drops it instead,
        for manifests written by other versions); missing keys take their defaults.
        """
        known = {f.name for f in cls.option_fields()}
        unknown = [k for k in values if k not in known]
        if unknown and not ignore_unknown:
            flags = ", ".join(sorted(known))
            raise InputError(f"{cls.__name__}: unknown option {unknown[0]!r}; the options are: {flags}")
        return cls(**{k: v for k, v in values.items() if k in known})

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def hash_dict(self) -> dict[str, Any]:
        """The significant options (JSON values): what the stage hash is made of."""
        return {f.name: _json_value(getattr(self, f.name)) for f in self.option_fields() if f.significant}

    # --- checks ------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise one InputError line naming the flag and the fix for the first bad value."""
        for f in self.option_fields():
            problem = _field_problem(f, getattr(self, f.name))
            if problem:
                raise InputError(problem)
        for name, message in self._problems():
            f = self.option_field(name)
            raise InputError(f"{f.flag} {message} (option {name})")

    def _problems(self) -> list[tuple[str, str]]:
        """Cross-field or structural problems as (field name, 'must be ...; fix') pairs."""
        return []

    def experimental_in_use(self) -> list[OptionField]:
        """The options whose value is an experimental mode (``OptionField.is_experimental``)."""
        return [f for f in self.option_fields() if f.is_experimental(getattr(self, f.name))]

    def summary(self) -> str:
        """A readable listing of every option with its value and help (like pycolmap's), under
        a line per group for grouped options."""
        fields = self.option_fields()
        width = max((len(f.name) for f in fields), default=0)
        lines = [f"{type(self).__name__}:"]
        current = None
        for f in fields:
            if f.group != current and f.group is not None:
                lines.append(f"  [{f.group}]")
            current = f.group
            shown = repr(getattr(self, f.name))
            mark = "" if f.significant else "  (not hashed)"
            lines.append(f"  {f.name:<{width}} = {shown:<12} {f.help}{mark}")
        return "\n".join(lines)


class GroupedOptions(Options):
    """Options made of nested groups (``group`` fields, each an :class:`Options` class).

    Subclasses are ``@dataclass(frozen=True, init=False)``: they are built from flat names
    (``Cls(voxel_size_m=0.1)``, what Luigi, the flags and manifests give), from group objects
    (``Cls(clustering=ClusteringOptions(...))``) or both (flat names win). ``opts.flat_name`` reads
    the option from its group. Each group validates itself; ``_problems`` may add checks that
    cross groups.
    """

    def __init__(self, **values: Any) -> None:
        groups = type(self).groups()
        of_name = _group_of_name(type(self))
        given: dict[str, Any] = {}
        flat: dict[str, dict[str, Any]] = {name: {} for name in groups}
        for key, value in values.items():
            if key in groups:
                if not isinstance(value, groups[key]):
                    raise TypeError(f"{type(self).__name__}: {key} must be a {groups[key].__name__}")
                given[key] = value
            elif key in of_name:
                flat[of_name[key]][key] = value
            else:
                raise TypeError(f"{type(self).__name__}() got an unexpected keyword argument {key!r}")
        for name, cls in groups.items():
            base = given.get(name)
            if base is not None and flat[name]:
                base = base.replace(**flat[name])
            object.__setattr__(self, name, cls(**flat[name]) if base is None else base)
        for name, message in self._problems():
            f = self.option_field(name)
            raise InputError(f"{f.flag} {message} (option {name})")

    def __getattr__(self, name: str) -> Any:
        # only reached when normal lookup fails: a flat option name reads through to its group
        group_name = _group_of_name(type(self)).get(name)
        if group_name is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(object.__getattribute__(self, group_name), name)

    @classmethod
    def groups(cls) -> dict[str, type]:
        """Group field name -> its options class, in declaration order."""
        return {f.name: f.metadata[_GROUP]["cls"] for f in dataclasses.fields(cls)}  # type: ignore[arg-type]

    @classmethod
    def group_help(cls, name: str) -> str:
        return next(f.metadata[_GROUP]["help"] for f in dataclasses.fields(cls) if f.name == name)  # type: ignore[arg-type]

    def replace(self: T, **changes: Any) -> T:
        groups = {name: getattr(self, name) for name in type(self).groups()}  # type: ignore[attr-defined]
        return type(self)(**{**groups, **changes})


def _json_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


_FIELDS_CACHE: dict[type, tuple[OptionField, ...]] = {}


_GROUP_OF_NAME: dict[type, dict[str, str]] = {}


def _group_of_name(cls: type) -> dict[str, str]:
    """Flat option name -> the group field holding it (a GroupedOptions class)."""
    if cls not in _GROUP_OF_NAME:
        _GROUP_OF_NAME[cls] = {f.name: f.group for f in _option_fields(cls) if f.group is not None}
    return _GROUP_OF_NAME[cls]


def _option_fields(cls: type) -> tuple[OptionField, ...]:
    if cls in _FIELDS_CACHE:
        return _FIELDS_CACHE[cls]
    hints = typing.get_type_hints(cls)
    out: list[OptionField] = []
    for fld in dataclasses.fields(cls):
        nested = fld.metadata.get(_GROUP)
        if nested is not None:
            out.extend(dataclasses.replace(f, group=fld.name) for f in _option_fields(nested["cls"]))
            continue
        meta = fld.metadata.get(_META)
        if meta is None:
            raise TypeError(f"{cls.__name__}.{fld.name}: declare options with tagmap.options.option()")
        kind, optional = _kind_of(hints[fld.name])
        out.append(
            OptionField(
                name=fld.name,
                kind=kind,
                optional=optional,
                default=fld.default,
                help=meta["help"],
                significant=meta["significant"],
                choices=meta["choices"],
                flag=meta["flag"] or "--" + fld.name.replace("_", "-"),
                aliases=meta["aliases"],
                config=meta["config"],
                minimum=meta["minimum"],
                exclusive_minimum=meta["exclusive_minimum"],
                maximum=meta["maximum"],
                exclusive_maximum=meta["exclusive_maximum"],
                metavar=meta["metavar"],
                example=meta["example"],
                experimental=meta["experimental"],
                experimental_choices=meta["experimental_choices"],
                unset_words=meta["unset_words"],
            )
        )
    _FIELDS_CACHE[cls] = tuple(out)
    return _FIELDS_CACHE[cls]


def _field_problem(f: OptionField, value: Any) -> str | None:
    """The one-line problem with ``value`` (flag, rule, value, fix, option name), or None."""
    if value is None:
        return None
    where = f"(option {f.name})"
    choices = f.choice_values()
    if choices is not None and value not in choices:
        return f"{f.flag} {value!r} is unknown; pass one of {', '.join(choices)} {where}"
    values = value if f.kind == "floats" else (value,) if f.kind in ("int", "float") else ()
    for v in values:
        rule = None
        if isinstance(v, float) and not math.isfinite(v):
            rule, fix = "a finite number", "pass a finite value"
        elif f.exclusive_minimum == 0 and not v > 0:
            rule, fix = "a positive number", "pass a value above 0"
        elif f.minimum is not None and v < f.minimum:
            rule, fix = f">= {f.minimum:g}", f"pass a value of at least {f.minimum:g}"
        elif f.exclusive_minimum is not None and not v > f.exclusive_minimum:
            rule, fix = f"> {f.exclusive_minimum:g}", f"pass a value above {f.exclusive_minimum:g}"
        elif f.maximum is not None and v > f.maximum:
            rule, fix = f"<= {f.maximum:g}", f"pass a value of at most {f.maximum:g}"
        elif f.exclusive_maximum is not None and not v < f.exclusive_maximum:
            rule, fix = f"< {f.exclusive_maximum:g}", f"pass a value below {f.exclusive_maximum:g}"
        if rule is not None:
            shown = f"{v:g}" if isinstance(v, float) else str(v)
            return f"{f.flag} must be {rule} (got {shown}); {fix} {where}"
    return None
