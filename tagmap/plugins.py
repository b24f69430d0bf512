"""Entry-point registries (``tagmap.taggers``, ``tagmap.readers``): names -> entry points, loaded
on use, so importing a registry is cheap and a third-party package adds a plug-in by declaring
one entry point. Standard library only."""

from __future__ import annotations

from typing import TYPE_CHECKING

from tagmap.errors import InputError

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

NOT_INSTALLED = "(none: is tagmap installed? run `make setup`)"


def registered(group: str) -> dict[str, EntryPoint]:
    """Every name of the entry-point ``group`` -> its entry point (not loaded), sorted by name.

    When two installed distributions declare the same name, the first one importlib.metadata
    reports wins (it is deterministic for one environment).
    """
    from importlib.metadata import entry_points  # on use: importing it costs a few ms at start-up

    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=group):
        found.setdefault(ep.name, ep)
    return dict(sorted(found.items()))


def entry_point(group: str, name: str, unknown: str) -> EntryPoint:
    """The entry point ``name`` of ``group``; else InputError ``unknown`` + the names there are."""
    registry = registered(group)
    if name not in registry:
        raise InputError(f"{unknown}{', '.join(registry) or NOT_INSTALLED}")
    return registry[name]
