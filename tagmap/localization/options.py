"""The options of localization (the pipeline's proposals stage and ``tagmap localize``).

Four groups, one per step (the authors' ``params["voxel_voting"]``, ``params["clustering"]``):

- ``voxel_voting`` (:class:`VotingOptions`): which voxels a viewpoint votes for (grid, frustum
  ends, surface-aware voting) and what a vote counts (votes or the ratio score);
- ``clustering`` (:class:`ClusteringOptions`): DBSCAN over the voted voxels and which clusters
  become proposals (``suppression``: vote peaks, or the paper's levels and containment);
- ``peaks`` (:class:`PeakOptions`): the vote peaks of ``suppression="peaks"`` (the default);
- ``regions`` (:class:`RegionOptions`): the tags localized as rooms, with their own settings.

The flat names (``voxel_size_m``, ``suppression``, ...) are the public contract: the Luigi
parameters, flags, ``luigi.cfg`` keys and the manifest's ``parameters.proposals`` use them, and
``LocalizationOptions(**flat)`` / ``from_dict`` take them; ``opts.voxel_size_m`` and
``opts.voxel_voting.voxel_size_m`` read the same value. Presets: ``default`` (the measured
recommendation), ``paper`` (the paper's algorithm as this project ran it before issue 13) and
``experimental`` (the defaults; the preset under which the modes that were measured and lost are
used without a note: docs/localization.md, "Experimental modes"). ``--help`` lists neither those
modes nor that preset; both stay accepted.

Standard library only, so the CLI can build its flags from :class:`LocalizationOptions` without
loading numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from tagmap.errors import InputError
from tagmap.options import GroupedOptions, Options, group, option

DEFAULT_FAR_CAP_M = 10.0
EPS_RULES = ("<", "<=")
SUPPRESSIONS = ("peaks", "contain", "explain", "none")
LEVEL_SUPPRESSIONS = ("contain", "explain", "none")  # the paper's per-level clusters, then suppression
EXPERIMENTAL_SUPPRESSIONS = ("explain", "none")  # measured and lost (docs/localization.md)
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
class VotingOptions(Options):
    """Which voxels a viewpoint votes for, and what a vote counts (paper section 3.2).

    voxel_size_m:       edge of the global voxel grid's cells.
    far_cap_m:          a frustum ends at min(far_m, far_cap_m); far_m NaN -> far_cap_m.
    max_frustum_voxels: refuse (TagmapError) a frustum whose volume needs more voxels than this.
    voting:             "frustum" (paper) or "surface" (only voxels near the surface a view saw:
                        the depth_grid column of viewpoints.parquet; views without one vote their
                        frustum, so a map without the column gives the paper's votes).
    surface_*:          the surface band and what holes and far ends do (voting="surface").
    score:              "votes" (paper) or "ratio" (negative evidence: votes over the kept views
                        whose frustum holds the voxel, shrunk by ratio_prior pseudo-views).
    ratio_*:            the ratio score's prior and floor (score="ratio").
    weight_by_confidence (experimental): levels on confidence-weighted votes (unknown
                        confidence = 1); the cluster's weighted maximum goes in ``score``.
    top_k:              use only the K most confident kept viewpoints of a tag (the ablations).
    """

    voxel_size_m: float = option(
        0.2, "edge of the global voxel grid in metres", aliases=("--voxel-size",), exclusive_minimum=0.0, metavar="M"
    )
    far_cap_m: float = far_cap_option()
    max_frustum_voxels: int = option(
        2_000_000, "refuse a frustum that needs more voxels than this (huge outdoor depths)", minimum=1, metavar="N"
    )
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
    weight_by_confidence: bool = option(
        False, "weight votes by the tagger's confidence (score column)", experimental=True
    )
    top_k: int | None = option(
        None,
        "use only the K most confident viewpoints of each tag (default: all; the ablations of the paper's table 3)",
        minimum=1,
        metavar="K",
        example=10,
    )

    def frusta_key(self) -> tuple:
        """The settings that decide which voxels a viewpoint votes (an engine's prepared frusta
        serve exactly the options with the same key)."""
        key: tuple = (self.voxel_size_m, self.far_cap_m, self.max_frustum_voxels, self.voting)
        if self.voting == "surface":
            key += (self.surface_front_m, self.surface_back_m, self.surface_holes, self.surface_far)
        return key


@dataclass(frozen=True)
class ClusteringOptions(Options):
    """DBSCAN over a tag's voted voxels, and which clusters become proposals.

    dbscan_eps_m, dbscan_min_samples: DBSCAN's radius and core threshold (the voxel itself included).
    dbscan_eps_rule:  "<" (a neighbour at exactly eps does not count: Open3D's radius test, the
                      authors' code) or "<=" (it counts: scikit-learn; the paper preset).
    suppression:      "peaks" (one proposal per vote peak: the ``peaks`` group) or "contain" (the
                      paper: a DBSCAN per vote level, a box containing a higher level's box dies);
                      "explain" and "none" are experimental.
    levels:           the normalized vote levels of the level suppressions (contain / explain / none).
    explain_ratio (experimental): suppression=explain's share.
    box_margin_m (experimental): every box grows by this on each side (0 = the paper).
    """

    dbscan_eps_m: float = option(
        0.4, "DBSCAN radius in metres", aliases=("--dbscan-eps",), exclusive_minimum=0.0, metavar="M"
    )
    dbscan_min_samples: int = option(5, "DBSCAN core threshold (the voxel itself included)", minimum=1, metavar="N")
    dbscan_eps_rule: str = option(
        "<",
        "DBSCAN neighbours at exactly eps: '<' leaves them out (Open3D, the authors' code), '<=' counts them "
        "(scikit-learn; this project's earlier rule, the paper preset)",
        choices=EPS_RULES,
    )
    suppression: str = option(
        "peaks",
        "which clusters become proposals: peaks (one per vote peak, split at vote valleys), contain (the "
        "paper: a DBSCAN per vote level, a box containing a higher level's box dies)",
        choices=SUPPRESSIONS,
        experimental_choices=EXPERIMENTAL_SUPPRESSIONS,
    )
    levels: tuple[float, ...] = option(
        (0.0, 0.25, 0.5, 0.75),
        "normalized vote levels in [0, 1), clustered separately, comma-separated (suppression=contain)",
        minimum=0.0,
        exclusive_maximum=1.0,
        metavar="L,L,...",
    )
    explain_ratio: float = option(
        0.5,
        "suppression=explain: a box dies when the higher-level boxes it contains hold this share of its voxels",
        exclusive_minimum=0.0,
        maximum=1.0,
        metavar="R",
        experimental=True,
    )
    box_margin_m: float = option(
        0.0,
        "grow every proposal box by this many metres on each side (the paper: 0)",
        minimum=0.0,
        metavar="M",
        experimental=True,
    )

    def _problems(self) -> list[tuple[str, str]]:
        if not self.levels:
            return [("levels", "must list at least one level in [0, 1); pass e.g. --levels 0,0.5")]
        return []


@dataclass(frozen=True)
class PeakOptions(Options):
    """``suppression="peaks"``: the vote field is cut at up to ``peak_levels`` thresholds, the cuts'
    clusters form a tree, and each vote peak at least ``peak_min_level`` high and
    ``peak_min_prominence`` prominent (shares of the tag's maximum) becomes one proposal, boxed down to
    ``peak_extent`` of its height."""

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


@dataclass(frozen=True)
class RegionOptions(Options):
    """Region tags (rooms): which tags, and the settings they use in place of the object ones
    (``LocalizationOptions.for_region``)."""

    region_tags: str = option(
        "rooms",
        "tags localized as regions with the region_* settings: rooms (the room tags of data/region_tags.txt), "
        "none, or a comma-separated list of tags",
        metavar="TAGS",
    )
    region_suppression: str = option(
        "peaks",
        "suppression of region tags (peaks: one room-sized box per vote peak)",
        choices=SUPPRESSIONS,
        experimental_choices=EXPERIMENTAL_SUPPRESSIONS,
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

    def _problems(self) -> list[tuple[str, str]]:
        if self.region_levels is not None and not self.region_levels:
            return [("region_levels", "must list at least one level in [0, 1), or be left unset")]
        if self.region_tags.strip() == "":
            return [("region_tags", "must be rooms, none or a comma-separated list of tags")]
        return []

    def tag_set(self) -> frozenset[str]:
        """The tags localized as regions (``region_tags`` resolved; "rooms" reads data/region_tags.txt)."""
        spec = self.region_tags.strip()
        if spec == "none":
            return frozenset()
        if spec == "rooms":
            from tagmap.rooms import region_tag_names

            return region_tag_names()
        return frozenset(t.strip() for t in spec.split(",") if t.strip())


@dataclass(frozen=True, init=False)
class LocalizationOptions(GroupedOptions):
    """Every setting of localization (written to the manifest under ``parameters.proposals``, flat),
    in four groups (the module docstring). ``LocalizationOptions(voxel_size_m=0.1)`` and
    ``LocalizationOptions(voxel_voting=VotingOptions(voxel_size_m=0.1))`` are the same options."""

    STAGE = "proposals"
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}  # filled below the class
    HIDDEN_PRESETS: ClassVar[tuple[str, ...]] = ("experimental",)  # accepted, not listed by --help

    voxel_voting: VotingOptions = group(
        VotingOptions, "voxel voting: which voxels each viewpoint votes for, and what a vote counts"
    )
    clustering: ClusteringOptions = group(
        ClusteringOptions, "clustering: DBSCAN over the voted voxels, and which clusters become proposals"
    )
    peaks: PeakOptions = group(PeakOptions, "peaks: one proposal per vote peak (suppression=peaks, the default)")
    regions: RegionOptions = group(
        RegionOptions, "regions: the tags localized as rooms, with their own settings (region_*)"
    )

    def hash_dict(self) -> dict[str, Any]:
        """The significant options, plus the sha256 of data/region_tags.txt when ``region_tags`` is
        "rooms" (an edited list changes the proposals)."""
        values = super().hash_dict()
        if self.regions.region_tags.strip() == "rooms":
            import hashlib

            from tagmap.resources import data_dir

            values["region_tags_sha256"] = hashlib.sha256((data_dir() / "region_tags.txt").read_bytes()).hexdigest()
        return values

    # --- presets and derived values ------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> LocalizationOptions:
        """The options of a named preset (``PRESETS``), with some fields changed."""
        if name not in cls.PRESETS:
            shown = [p for p in cls.PRESETS if p not in cls.HIDDEN_PRESETS]
            raise InputError(f"--preset {name!r} is unknown; pass one of {', '.join(shown)}")
        return cls(**{**cls.PRESETS[name], **overrides})

    def region_tag_set(self) -> frozenset[str]:
        """The tags localized as regions (``RegionOptions.tag_set``)."""
        return self.regions.tag_set()

    def for_region(self) -> LocalizationOptions:
        """The options a region tag is localized with (the region_* settings in place of the object ones)."""
        r = self.regions
        return self.replace(
            suppression=r.region_suppression,
            peak_extent=r.region_peak_extent,
            levels=r.region_levels if r.region_levels is not None else self.clustering.levels,
            score=r.region_score,
        )


# The paper's algorithm as this project ran it before issue 13 (tests/test_paper_preset.py holds
# its results): grid DBSCAN with neighbours at exactly eps, containment suppression, every tag an
# object, votes, whole frusta. "default" is the recommendation measured in docs/evaluation.md;
# "experimental" is the defaults, the preset to name when using the modes that were measured and
# lost (explain / none suppression, confidence weighting, box margins: docs/localization.md).
PAPER = {
    "dbscan_eps_rule": "<=",
    "suppression": "contain",
    "region_tags": "none",
    "score": "votes",
    "voting": "frustum",
    "box_margin_m": 0.0,
}
LocalizationOptions.PRESETS.update({"default": {}, "paper": PAPER, "experimental": {}})
