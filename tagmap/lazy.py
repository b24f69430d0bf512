"""Names a package exports but imports only on first use (PEP 562 module ``__getattr__``).

A package that keeps its ``__init__`` light (``tagmap.localization``: its options stay free of
numpy; ``tagmap.sfm``: pycolmap loads only when SfM runs) lists, per submodule, the names it
exports, and lets ``lazy_attribute`` import them when they are first read::

    _EXPORTS = {"tagmap.sfm.run": "run_sfm", "tagmap.sfm.scale": "robust_scale similarity_align"}

    def __getattr__(name: str) -> Any:
        return lazy_attribute(__name__, _EXPORTS, name)

The package also imports the names under ``TYPE_CHECKING`` so that mypy sees them.
"""

from __future__ import annotations

import importlib
from typing import Any


def lazy_attribute(package: str, exports: dict[str, str], name: str) -> Any:
    """``name`` from the submodule of ``exports`` (module -> its exported names, space-separated)
    that exports it; AttributeError, as for any module, when none does."""
    for module, names in exports.items():
        if name in names.split():
            return getattr(importlib.import_module(module), name)
    raise AttributeError(f"module {package!r} has no attribute {name!r}")
