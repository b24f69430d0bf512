"""3D localization of tags by frustum voting on one global voxel grid (paper, section 3.2).

For a tag, every kept viewpoint that saw it votes for the voxels whose centres lie inside its
viewing frustum; the voted voxels are clustered with an exact grid DBSCAN; each cluster becomes an
axis-aligned box, and the boxes become proposals (one per vote peak by default, or the paper's
levels with containment suppression), ranked and named ``tag#k``. The settings are
``LocalizationOptions`` (``options``: four groups, voxel voting, clustering, peaks, regions).

One API module (``proposals``: ``localize_all``, ``localize_tag``, ``empty_proposals``,
``build_index``) does the dispatch, suppression, ranking and the table; an engine (``engine``: the
interface and the rules every engine follows) turns a tag's viewpoints into candidates. The
library's engine is the grid engine (``fast``, ``fast_clustering``, ``fast_peaks``, ``index``);
the reference it is checked against lives in ``tests/localization_reference.py``.
Shared geometry: ``grid`` (voxel keys, centres, DBSCAN's ball), ``frusta`` (planes, surface
voting), ``clustering`` (exact DBSCAN on integer points for any radius).

The names below are imported lazily, so ``tagmap.localization.options`` stays free of numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tagmap.lazy import lazy_attribute

if TYPE_CHECKING:  # the names as mypy sees them; at run time they load on first use
    from tagmap.localization.clustering import grid_dbscan, multi_level_dbscan
    from tagmap.localization.frusta import effective_planes
    from tagmap.localization.options import LocalizationOptions
    from tagmap.localization.proposals import build_index, empty_proposals, localize_all, localize_tag

_EXPORTS = {  # submodule -> the names it exports
    "tagmap.localization.options": "LocalizationOptions",
    "tagmap.localization.frusta": "effective_planes",
    "tagmap.localization.clustering": "grid_dbscan multi_level_dbscan",
    "tagmap.localization.proposals": "localize_all localize_tag empty_proposals build_index",
}

__all__ = [
    "LocalizationOptions",
    "build_index",
    "effective_planes",
    "empty_proposals",
    "grid_dbscan",
    "localize_all",
    "localize_tag",
    "multi_level_dbscan",
]


def __getattr__(name: str) -> Any:
    return lazy_attribute(__name__, _EXPORTS, name)
