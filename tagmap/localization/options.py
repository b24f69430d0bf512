"""The options of localization (the pipeline's proposals stage and ``tagmap localize``).

Standard library only, so the CLI can build its flags from :class:`LocalizationOptions` without
loading numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tagmap.options import Options, option

DEFAULT_FAR_CAP_M = 10.0


def far_cap_option() -> Any:
    """``far_cap_m``: ONE Luigi parameter / flag that feeds the depth stage (far planes) and
    localization (frustum ends); both options classes declare it with this one definition."""
    return option(
        DEFAULT_FAR_CAP_M,
        "far plane cap in metres: a viewpoint's far plane is min(p80 depth, cap), frusta end there",
        aliases=("--far-cap",),
        exclusive_minimum=0.0,
        metavar="M",
    )


@dataclass(frozen=True)
class LocalizationOptions(Options):
    """Every setting of localization (written to the manifest under ``parameters.proposals``).

    voxel_size_m:         edge of the global voxel grid's cells.
    levels:               normalized vote levels in [0, 1); each is clustered separately.
    dbscan_eps_m:         DBSCAN neighbourhood radius (distance <= eps counts).
    dbscan_min_samples:   DBSCAN core-point threshold, the point itself included.
    far_cap_m:            a frustum ends at min(far_m, far_cap_m); far_m NaN -> far_cap_m.
    max_frustum_voxels:   refuse (TagmapError) a frustum whose volume needs more voxels than this.
    weight_by_confidence: levels on confidence-weighted votes (unknown confidence = 1); the
                          cluster's weighted maximum goes in ``score``; ``votes`` stays unweighted.
    top_k:                use only the K most confident kept viewpoints of a tag (None = all).
    """

    STAGE = "proposals"

    voxel_size_m: float = option(
        0.2, "edge of the global voxel grid in metres", aliases=("--voxel-size",), exclusive_minimum=0.0, metavar="M"
    )
    levels: tuple[float, ...] = option(
        (0.0, 0.25, 0.5, 0.75),
        "normalized vote levels in [0, 1), clustered separately, comma-separated",
        minimum=0.0,
        exclusive_maximum=1.0,
        metavar="L,L,...",
    )
    dbscan_eps_m: float = option(
        0.4, "DBSCAN radius in metres", aliases=("--dbscan-eps",), exclusive_minimum=0.0, metavar="M"
    )
    dbscan_min_samples: int = option(5, "DBSCAN core threshold (the voxel itself included)", minimum=1, metavar="N")
    far_cap_m: float = far_cap_option()
    max_frustum_voxels: int = option(
        2_000_000, "refuse a frustum that needs more voxels than this (huge outdoor depths)", minimum=1, metavar="N"
    )
    weight_by_confidence: bool = option(False, "weight votes by the tagger's confidence (score column)")
    top_k: int | None = option(
        None, "use only the K most confident viewpoints of each tag (default: all)", minimum=1, metavar="K", example=10
    )

    def _problems(self) -> list[tuple[str, str]]:
        if not self.levels:
            return [("levels", "must list at least one level in [0, 1); pass e.g. --levels 0,0.5")]
        return []
