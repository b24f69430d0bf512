"""3D localization of tags by frustum voting on one global voxel grid (paper, section 3.2).

For a tag, every kept viewpoint that saw it votes for the voxels whose centres lie inside its
viewing frustum (``frusta``); the voxels above each normalized vote level (``voting``) are
clustered with an exact grid DBSCAN (``clustering``); each cluster becomes an axis-aligned box,
boxes that contain a higher level's box are suppressed, and the rest are ranked and named
``tag#k`` (``proposals``). The settings are ``LocalizationOptions`` (``options``).

Speed: each viewpoint's frustum voxels are computed once and shared by every tag it saw; a tag's
votes are then counted over the concatenated voxel ids of its viewpoints.

The names below are imported lazily, so ``tagmap.localization.options`` stays free of numpy.
"""

from __future__ import annotations

import importlib
from typing import Any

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

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
