"""3D localization of tags by frustum voting on one global voxel grid (paper, section 3.2).

For a tag, every kept viewpoint that saw it votes for the voxels whose centres lie inside its
viewing frustum (``frusta``); the voxels above each normalized vote level (``voting``) are
clustered with an exact grid DBSCAN (``clustering``); each cluster becomes an axis-aligned box,
boxes that contain a higher level's box are suppressed, and the rest are ranked and named
``tag#k`` (``proposals``). The settings are ``LocalizationOptions`` (``options``).

Speed: each viewpoint's frustum voxels are computed once and shared by every tag it saw; a tag's
votes are then counted over the concatenated voxel ids of its viewpoints. Issue 12's fast path
(``index``: one frustum index of the map; ``fast`` / ``fast_clustering``: bincount votes on a dense
grid, exact grid DBSCAN) gives the same tables wherever ``fast.covers(options)``; the modules
above are the reference (``localize_all(..., reference=True)``).

The names below are imported lazily, so ``tagmap.localization.options`` stays free of numpy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names as mypy sees them; at run time they load on first use
    from tagmap.localization.clustering import grid_dbscan, multi_level_dbscan
    from tagmap.localization.frusta import FrustumVoxels, effective_planes, frustum_voxel_ijk
    from tagmap.localization.options import LocalizationOptions
    from tagmap.localization.proposals import empty_proposals, localize_all, localize_tag

_EXPORTS = {
    "LocalizationOptions": "tagmap.localization.options",
    "FrustumVoxels": "tagmap.localization.frusta",
    "frustum_voxel_ijk": "tagmap.localization.frusta",
    "effective_planes": "tagmap.localization.frusta",
    "grid_dbscan": "tagmap.localization.clustering",
    "multi_level_dbscan": "tagmap.localization.clustering",
    "localize_all": "tagmap.localization.proposals",
    "localize_tag": "tagmap.localization.proposals",
    "empty_proposals": "tagmap.localization.proposals",
}

__all__ = [
    "FrustumVoxels",
    "LocalizationOptions",
    "effective_planes",
    "empty_proposals",
    "frustum_voxel_ijk",
    "grid_dbscan",
    "localize_all",
    "localize_tag",
    "multi_level_dbscan",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
