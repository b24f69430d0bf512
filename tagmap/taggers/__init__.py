"""Taggers, found by name through the ``tagmap.taggers`` entry-point group.

Built-ins (declared in pyproject.toml): ``efficientnet-lite0`` (default, offline), ``ram``,
``ram_plus`` and ``labels``. A third-party package adds its own tagger by declaring an entry
point in the same group (docs/taggers.md has a ten-line example); nothing here needs editing.

Importing this package is cheap: a tagger's module (and torch) is imported only when that
tagger is created.
"""

from __future__ import annotations

import inspect
from typing import TYPE_CHECKING, Any

from tagmap.errors import InputError, TagmapError
from tagmap.plugins import entry_point, registered
from tagmap.taggers.base import Tagger, TaggerInput, TagList

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

ENTRY_POINT_GROUP = "tagmap.taggers"
DEFAULT_TAGGER = "efficientnet-lite0"
# the labels tagger's default: an instance must cover this share of the image (the option's help shows it)
LABELS_MIN_PIXEL_FRACTION = 0.005

__all__ = [
    "DEFAULT_TAGGER",
    "ENTRY_POINT_GROUP",
    "Tagger",
    "TaggerInput",
    "TagList",
    "available_taggers",
    "create_tagger",
    "tagger_class",
]


def available_taggers() -> dict[str, EntryPoint]:
    """Every registered tagger name -> its entry point (not loaded), sorted by name."""
    return registered(ENTRY_POINT_GROUP)


def tagger_class(name: str) -> type[Tagger]:
    """Load the class registered under ``name``; InputError listing the names for an unknown one."""
    ep = entry_point(ENTRY_POINT_GROUP, name, f"unknown tagger {name!r}; available taggers: ")
    try:
        cls = ep.load()
    except ImportError as exc:
        raise TagmapError(f"tagger {name!r} ({ep.value}) could not be imported: {exc}") from exc
    except AttributeError as exc:
        raise TagmapError(f"tagger {name!r}: entry point {ep.value} names nothing importable: {exc}") from exc
    if not (inspect.isclass(cls) and issubclass(cls, Tagger)):
        raise TagmapError(f"tagger {name!r}: entry point {ep.value} is not a tagmap.taggers.base.Tagger subclass")
    return cls


def create_tagger(name: str, **options: Any) -> Tagger:
    """Instantiate the tagger registered under ``name`` with keyword ``options``.

    Options the tagger's constructor does not accept are reported as one InputError line that
    lists the options it does accept (instead of a TypeError traceback).
    """
    cls = tagger_class(name)
    signature = inspect.signature(cls.__init__)
    params = list(signature.parameters.values())[1:]  # drop self
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params)
    accepted = [
        p.name for p in params if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    ]
    unknown = [k for k in options if k not in accepted]
    if unknown and not takes_any:
        raise InputError(
            f"tagger {name!r} does not take option(s) {', '.join(unknown)}; "
            f"it accepts: {', '.join(accepted) or '(none)'}"
        )
    if getattr(cls, "uses_model_store", False) and options.get("checkpoint") is None:
        from tagmap.models import registered_files  # the factory knows the model store, the tagger does not

        options = registered_files(name, options)
    return cls(**options)
