"""The options of localization (the pipeline's proposals stage and ``tagmap localize``).

Standard library only, so the CLI can build its flags from :class:`LocalizationOptions` without
loading numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from tagmap.errors import InputError
from tagmap.options import Options, option

DEFAULT_FAR_CAP_M = 10.0
EPS_RULES = ("<", "<=")
SUPPRESSIONS = ("peaks", "contain", "explain", "none")
SCORES = ("votes", "ratio")
RATIO_SHRINKS = ("base", "zero")
VOTINGS = ("frustum", "surface")
SURFACE_HOLES = ("frustum", "skip")
SURFACE_FARS = ("grid", "plane")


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

    The paper's algorithm (section 3.2):
    voxel_size_m:         edge of the global voxel grid's cells.
    levels:               normalized vote levels in [0, 1); each is clustered separately.
    dbscan_eps_m:         DBSCAN neighbourhood radius.
    dbscan_min_samples:   DBSCAN core-point threshold, the point itself included.
    far_cap_m:            a frustum ends at min(far_m, far_cap_m); far_m NaN -> far_cap_m.
    max_frustum_voxels:   refuse (TagmapError) a frustum whose volume needs more voxels than this.
    weight_by_confidence: levels on confidence-weighted votes (unknown confidence = 1); the
                          cluster's weighted maximum goes in ``score``; ``votes`` stays unweighted.
    top_k:                use only the K most confident kept viewpoints of a tag (None = all).

    Issue 13's options (docs/localization.md; measured in docs/evaluation.md). The defaults are the
    measured recommendation; ``LocalizationOptions.preset("paper")`` (``PRESETS["paper"]``) is the
    paper's algorithm as this project ran it before, bit for bit:
    dbscan_eps_rule:      "<" (a neighbour at exactly eps does not count: Open3D's radius test, the
                          authors' code) or "<=" (it counts: scikit-learn; this project's earlier rule).
    suppression:          "contain" (paper: a box containing a higher level's box dies), "explain"
                          (only when the contained higher boxes hold >= explain_ratio of its voxels),
                          "none", or "peaks" (one proposal per vote peak: split at vote valleys).
    peak_*:               the peaks' cuts, height and prominence floors, and box extent.
    region_tags:          tags localized as regions (rooms): "rooms" (data/region_tags.txt),
                          "none", or a comma-separated list; they use the region_* settings.
    score:                "votes" (paper) or "ratio" (negative evidence: votes over the kept views
                          whose frustum holds the voxel, shrunk by ratio_prior pseudo-views).
    voting:               "frustum" (paper) or "surface" (only voxels near the surface a view saw:
                          the depth_grid column of viewpoints.parquet; views without one vote their
                          frustum, so a map without the column gives the paper's votes).
    box_margin_m:         every box grows by this on each side (0 = the paper).
    """

    STAGE = "proposals"
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}  # filled below the class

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
    # --- issue 13: clustering and suppression -----------------------------------------------------
    dbscan_eps_rule: str = option(
        "<",
        "DBSCAN neighbours at exactly eps: '<' leaves them out (Open3D, the authors' code), '<=' counts them "
        "(scikit-learn; this project's earlier rule, the paper preset)",
        choices=EPS_RULES,
    )
    suppression: str = option(
        "peaks",
        "which clusters become proposals: peaks (one per vote peak, split at vote valleys), contain (the "
        "paper: a box containing a higher level's box dies), explain (dies only when the contained boxes "
        "hold explain_ratio of its voxels), none",
        choices=SUPPRESSIONS,
    )
    explain_ratio: float = option(
        0.5,
        "suppression=explain: a box dies when the higher-level boxes it contains hold this share of its voxels",
        exclusive_minimum=0.0,
        maximum=1.0,
        metavar="R",
    )
    peak_levels: int = option(
        24,
        "suppression=peaks: vote cuts per tag (every vote count when a tag has fewer votes)",
        minimum=2,
        maximum=256,
        metavar="N",
    )
    peak_min_level: float = option(
        0.25,
        "suppression=peaks: a peak must reach this share of the tag's maximum vote",
        minimum=0.0,
        maximum=1.0,
        metavar="L",
    )
    peak_min_prominence: float = option(
        0.25,
        "suppression=peaks: a peak must rise this share of the maximum above the valley joining it to a higher one",
        minimum=0.0,
        maximum=1.0,
        metavar="L",
    )
    peak_extent: float = option(
        0.75,
        "suppression=peaks: a peak's box is its cluster down to this share of its height (smaller: larger boxes)",
        exclusive_minimum=0.0,
        maximum=1.0,
        metavar="L",
    )
    # --- issue 13: regions (rooms) ----------------------------------------------------------------
    region_tags: str = option(
        "rooms",
        "tags localized as regions with the region_* settings: rooms (the room tags of data/region_tags.txt), "
        "none, or a comma-separated list of tags",
        metavar="TAGS",
    )
    region_suppression: str = option(
        "peaks", "suppression of region tags (peaks: one room-sized box per vote peak)", choices=SUPPRESSIONS
    )
    region_peak_extent: float = option(
        0.5,
        "region tags, suppression=peaks: box down to this share of the peak's height (0.5: half maximum)",
        exclusive_minimum=0.0,
        maximum=1.0,
        metavar="L",
    )
    region_levels: tuple[float, ...] | None = option(
        None,
        "vote levels of region tags with the level suppressions (default: levels)",
        minimum=0.0,
        exclusive_maximum=1.0,
        metavar="L,L,...",
        example=(0.25,),
    )
    region_score: str = option(
        "votes",
        "score of region tags: votes, or ratio as objects (negative evidence is wrong for inferred rooms: a "
        "kitchen view without the fridge is still in the kitchen)",
        choices=SCORES,
    )
    # --- issue 13: scores ----------------------------------------------------------------------------
    score: str = option(
        "votes",
        "what the levels cut: votes (paper), or ratio: votes over the kept views whose frustum holds the voxel "
        "(negative evidence; best with near-perfect tags, collapses when the tagger misses objects)",
        choices=SCORES,
    )
    ratio_prior: float = option(
        30.0,
        "score=ratio: pseudo-views of the prior that shrinks the ratio (few views cannot look certain)",
        minimum=0.0,
        metavar="K",
    )
    ratio_shrink: str = option(
        "base",
        "score=ratio: the prior's pseudo-views count at the tag's base rate (base) or as untagged (zero)",
        choices=RATIO_SHRINKS,
    )
    ratio_min_votes: int = option(
        2, "score=ratio: a voxel above level 0 needs at least this many votes", minimum=1, metavar="N"
    )
    # --- issue 13: surface-aware voting ------------------------------------------------------------
    voting: str = option(
        "frustum",
        "frustum (paper: a view votes its whole frustum) or surface (only voxels near the surface it saw, from "
        "the depth_grid column; views without a grid vote their frustum)",
        choices=VOTINGS,
    )
    surface_front_m: float = option(
        0.2,
        "voting=surface: voxels up to this many metres in front of the nearest seen surface of a grid cell vote",
        minimum=0.0,
        metavar="M",
    )
    surface_back_m: float = option(
        0.4,
        "voting=surface: voxels up to this many metres behind the farthest seen surface of a grid cell vote",
        minimum=0.0,
        metavar="M",
    )
    surface_holes: str = option(
        "frustum",
        "voting=surface: a grid cell without depth votes its whole ray (frustum) or nothing (skip)",
        choices=SURFACE_HOLES,
    )
    surface_far: str = option(
        "grid",
        "voting=surface: frusta end at the far plane (plane, p80 depth) or behind the farthest seen surface "
        "(grid: + surface_back_m, capped by far_cap_m)",
        choices=SURFACE_FARS,
    )
    box_margin_m: float = option(
        0.0,
        "grow every proposal box by this many metres on each side (the paper: 0)",
        minimum=0.0,
        metavar="M",
    )

    def _problems(self) -> list[tuple[str, str]]:
        if not self.levels:
            return [("levels", "must list at least one level in [0, 1); pass e.g. --levels 0,0.5")]
        if self.region_levels is not None and not self.region_levels:
            return [("region_levels", "must list at least one level in [0, 1), or be left unset")]
        if self.region_tags.strip() == "":
            return [("region_tags", "must be rooms, none or a comma-separated list of tags")]
        return []

    def hash_dict(self) -> dict[str, Any]:
        """The significant options, plus the sha256 of data/region_tags.txt when ``region_tags`` is
        "rooms" (an edited list changes the proposals)."""
        values = super().hash_dict()
        if self.region_tags.strip() == "rooms":
            import hashlib

            from tagmap.resources import data_dir

            values["region_tags_sha256"] = hashlib.sha256((data_dir() / "region_tags.txt").read_bytes()).hexdigest()
        return values

    # --- presets and derived values ------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> LocalizationOptions:
        """The options of a named preset (``PRESETS``), with some fields changed."""
        if name not in cls.PRESETS:
            raise InputError(f"--preset {name!r} is unknown; pass one of {', '.join(cls.PRESETS)}")
        return cls(**{**cls.PRESETS[name], **overrides})

    def region_tag_set(self) -> frozenset[str]:
        """The tags localized as regions (``region_tags`` resolved; "rooms" reads data/region_tags.txt)."""
        spec = self.region_tags.strip()
        if spec == "none":
            return frozenset()
        if spec == "rooms":
            from tagmap.rooms import region_tag_names

            return region_tag_names()
        return frozenset(t.strip() for t in spec.split(",") if t.strip())

    def for_region(self) -> LocalizationOptions:
        """The options a region tag is localized with (the region_* settings in place of the object ones)."""
        return self.replace(
            suppression=self.region_suppression,
            peak_extent=self.region_peak_extent,
            levels=self.region_levels if self.region_levels is not None else self.levels,
            score=self.region_score,
        )


# The paper's algorithm as this project ran it before issue 13 (tests/test_paper_preset.py holds
# its results): grid DBSCAN with neighbours at exactly eps, containment suppression, every tag an
# object, votes, whole frusta. "default" is the recommendation measured in docs/evaluation.md.
PAPER = {
    "dbscan_eps_rule": "<=",
    "suppression": "contain",
    "region_tags": "none",
    "score": "votes",
    "voting": "frustum",
    "box_margin_m": 0.0,
}
LocalizationOptions.PRESETS.update({"default": {}, "paper": PAPER})
