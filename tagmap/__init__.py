"""tagmap: text-based 3D tag maps (Zhang et al., CoRL 2024).

The domain library: viewpoints, the tag map and its artifacts, taggers, filters, localization,
the pose graph, evaluation and the LLM tool API, and the pipeline's stages as plain Python
(`tagmap.stages`, `tagmap.mapdir` for the map directory OUT, `tagmap.driver.build_map`). It knows
nothing of Luigi; the Luigi pipeline (the `pipeline` package) only wires these pieces.
Conventions: docs/conventions.md.

Deprecated module paths: the nine modules that write and check OUT moved into `tagmap.mapdir`
(docs/architecture.md, "The map directory package"). `tagmap.artifacts`, `tagmap.workspace`,
`tagmap.publish`, ... still import, as the very module objects of `tagmap.mapdir.*` (one finder
below, loaded on first use, with a DeprecationWarning); the library itself imports only the new
paths.
"""

from __future__ import annotations

import sys
from typing import Any

__version__ = "0.1.0"

MOVED_MODULES = {
    f"tagmap.{name}": f"tagmap.mapdir.{name}"
    for name in (
        "artifacts",
        "artifact_checks",
        "atomic",
        "buildlock",
        "cleanup",
        "hashing",
        "integrity",
        "publish",
        "workspace",
    )
}


class _MovedModuleFinder:
    """``import tagmap.workspace`` (and ``from tagmap import workspace``) gives the module
    ``tagmap.mapdir.workspace`` itself: one object under two names, so state and monkeypatches
    are shared."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name not in MOVED_MODULES:
            return None
        from importlib.util import spec_from_loader

        loader: Any = self  # a loader by its two methods below
        return spec_from_loader(name, loader)

    def create_module(self, spec: Any) -> Any:
        import importlib
        import warnings

        new = MOVED_MODULES[spec.name]
        warnings.warn(f"{spec.name} is deprecated: import {new}", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module: Any) -> None:
        """The module is the already imported ``tagmap.mapdir`` one: nothing to run."""


if not any(type(f).__name__ == "_MovedModuleFinder" for f in sys.meta_path):
    sys.meta_path.append(_MovedModuleFinder())


def __getattr__(name: str) -> Any:
    """``tagmap.workspace`` as an attribute, before anything imported it (deprecated path)."""
    if f"tagmap.{name}" in MOVED_MODULES:
        import importlib

        return importlib.import_module(f"tagmap.{name}")
    raise AttributeError(f"module 'tagmap' has no attribute {name!r}")
