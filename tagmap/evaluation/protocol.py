"""Evaluation protocols: every constant that decides how proposals are scored, in one object.

Two presets:

- ``authors`` (the default of every table compared with the paper): the rules of the authors'
  public evaluation code (leggedrobotics/tagmap, ``tag_mapping/evaluation``), which produced the
  paper's tables. Where that code and the paper's text disagree, the code wins.
- ``tagmap``: this project's earlier protocol, kept with exactly its former numbers.

Each field is one independent choice, so that each difference between the two can be measured
alone (``ablation_variants``; docs/evaluation.md has the table). Fields:

Grid graph (``grid_graph.py``)
    ``spacing_m``: lattice spacing (both 0.5 m).
    ``lattice_origin``: ``"centred"`` (points centred in the geometry's bounds, equal margins) or
    ``"min_corner"`` (authors: anchored at the bounds' minimum minus ``lattice_outer_pad_m``,
    ``ceil((max - min + 2 pad) / spacing)`` points per axis, the last may stop short of max + pad).
    ``connectivity``: 6 (authors: axis neighbours only) or 26 (diagonals too).
    ``edge_length``: ``"hops"`` (authors: a path is its number of edges times the spacing) or
    ``"euclidean"`` (each edge its length).
    ``inside_rule``: ``"fraction"`` (authors: the share of the ``inside_k`` nearest vertices with
    ``(point - vertex) . normal >= 0`` must exceed ``inside_min_fraction``) or ``"mean_dot"``
    (the mean of those dot products must exceed ``inside_min_mean_dot_m``). Both also need the
    mean distance to the ``inside_k`` vertices to be at most ``inside_max_mean_distance_m``.
    ``largest_component``: keep only the largest connected set of nodes (tagmap) or all (authors).
    ``line_end_tolerance_m``: a straight line (grid edge, node-to-box line) is blocked when the
    mesh is hit more than this before its end (authors: 0, any hit before the end blocks).

Node assignment (``assignment.py``)
    ``proposal_fallback``: what a proposal box without a node inside gets.
    ``"voxel"`` (authors): the box's extent on each axis is raised to at least
    ``proposal_min_extent_factor * spacing`` (the authors' ``MAGIC_EXTENT_SCALING_CONSTANT``,
    2 x 1.414) about its centre; of the nodes in that box, those whose nearest point of the
    original box lies in the node's own voxel (infinity norm <= spacing / 2) with a free line.
    ``"pad"`` (tagmap): the nodes of the box padded by ``proposal_pad_m`` (None: the spacing)
    that see the box's nearest point along a free line.
    ``object_label_inflation_m``: an object label also takes the nodes within this Euclidean
    distance of its box with a free line to the nearest box point (both 1 m, ObjectNav radius).

Metrics (``metrics.py``)
    ``unreachable_nodes``: ``"ignore"`` (authors: a P2E / E2P mean runs over the nodes that reach
    the other side; inf only when none does) or ``"miss"`` (one unreachable node makes it inf).
    ``class_without_proposals``: ``"drop"`` (authors: E2P is undefined, the class has no recall
    entry) or ``"recall_zero"`` (its instances count as missed).
    ``class_without_gt_nodes``: ``"skip"`` (authors: no labelled node for the class in a scene,
    so its proposals get no P2E there) or ``"miss"`` (P2E = inf).
    ``threshold_comparison``: ``"<"`` (a proposal is relevant when P2E is *under* the threshold,
    the paper's word; the authors' table script is not public) or ``"<="``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace

from tagmap.errors import InputError

# The authors' lattice config (evaluation/config/lattice_graph_creation/matterport.yaml) and
# their proposal fallback constant (2 x 1.414, "1.414 ~ sqrt(2)").
AUTHORS_EXTENT_SCALING = 2 * 1.414

_CHOICES = {
    "lattice_origin": ("centred", "min_corner"),
    "connectivity": (6, 26),
    "edge_length": ("hops", "euclidean"),
    "inside_rule": ("fraction", "mean_dot"),
    "proposal_fallback": ("voxel", "pad"),
    "unreachable_nodes": ("ignore", "miss"),
    "class_without_proposals": ("drop", "recall_zero"),
    "class_without_gt_nodes": ("skip", "miss"),
    "threshold_comparison": ("<", "<="),
}

# Fields that shape the grid graph (a graph built for one protocol serves another with the same).
GRID_FIELDS = (
    "spacing_m",
    "lattice_origin",
    "lattice_outer_pad_m",
    "connectivity",
    "edge_length",
    "inside_rule",
    "inside_k",
    "inside_min_fraction",
    "inside_min_mean_dot_m",
    "inside_max_mean_distance_m",
    "largest_component",
    "line_end_tolerance_m",
)


@dataclass(frozen=True)
class EvalProtocol:
    """How proposals are scored (see the module docstring for every field)."""

    name: str
    spacing_m: float
    lattice_origin: str
    lattice_outer_pad_m: float
    connectivity: int
    edge_length: str
    inside_rule: str
    inside_k: int
    inside_min_fraction: float
    inside_min_mean_dot_m: float
    inside_max_mean_distance_m: float
    largest_component: bool
    line_end_tolerance_m: float
    proposal_fallback: str
    proposal_pad_m: float | None
    proposal_min_extent_factor: float
    object_label_inflation_m: float
    unreachable_nodes: str
    class_without_proposals: str
    class_without_gt_nodes: str
    threshold_comparison: str

    def __post_init__(self) -> None:
        for key, allowed in _CHOICES.items():
            if getattr(self, key) not in allowed:
                raise InputError(
                    f"protocol option {key}={getattr(self, key)!r}: choose one of {', '.join(map(str, allowed))}"
                )
        for key in ("spacing_m", "inside_k", "inside_max_mean_distance_m", "proposal_min_extent_factor"):
            if not getattr(self, key) > 0:
                raise InputError(f"protocol option {key}={getattr(self, key)!r}: must be positive")
        for key in ("lattice_outer_pad_m", "line_end_tolerance_m", "object_label_inflation_m"):
            if getattr(self, key) < 0:
                raise InputError(f"protocol option {key}={getattr(self, key)!r}: must not be negative")
        if self.proposal_pad_m is not None and self.proposal_pad_m < 0:
            raise InputError(f"protocol option proposal_pad_m={self.proposal_pad_m!r}: must not be negative")

    @property
    def base(self) -> str:
        """The preset this protocol started from (``authors`` or ``tagmap``)."""
        return self.name.split("+", 1)[0]

    def constants(self) -> dict:
        """Every constant, by field name (no ``name``)."""
        d = asdict(self)
        d.pop("name")
        return d

    def overrides(self) -> dict:
        """The constants that differ from the preset this protocol started from."""
        preset = PRESETS.get(self.base)
        if preset is None:
            return {}
        return {k: v for k, v in self.constants().items() if v != getattr(preset, k)}

    def grid_key(self) -> tuple:
        return tuple((k, getattr(self, k)) for k in GRID_FIELDS)

    def with_options(self, name: str | None = None, **options) -> EvalProtocol:
        """A copy with some constants changed; named ``base+key=value,...`` unless ``name`` is given."""
        unknown = set(options) - {f.name for f in fields(self)} - {"name"}
        if unknown:
            raise InputError(
                f"unknown protocol option(s) {', '.join(sorted(unknown))}; options: {', '.join(OPTION_NAMES)}"
            )
        new = replace(self, **options)
        if name is None:
            diff = new.overrides()
            name = new.base + ("+" + ",".join(f"{k}={v}" for k, v in diff.items()) if diff else "")
        return replace(new, name=name)

    def to_dict(self) -> dict:
        return {"name": self.name, "base": self.base, "constants": self.constants(), "overrides": self.overrides()}


AUTHORS = EvalProtocol(
    name="authors",
    spacing_m=0.5,
    lattice_origin="min_corner",
    lattice_outer_pad_m=0.1,
    connectivity=6,
    edge_length="hops",
    inside_rule="fraction",
    inside_k=10,
    inside_min_fraction=0.0,
    inside_min_mean_dot_m=1e-3,  # unused by the fraction rule
    inside_max_mean_distance_m=2.0,
    largest_component=False,
    line_end_tolerance_m=0.0,
    proposal_fallback="voxel",
    proposal_pad_m=None,  # unused by the voxel rule
    proposal_min_extent_factor=AUTHORS_EXTENT_SCALING,
    object_label_inflation_m=1.0,
    unreachable_nodes="ignore",
    class_without_proposals="drop",
    class_without_gt_nodes="skip",
    threshold_comparison="<",
)

TAGMAP = EvalProtocol(
    name="tagmap",
    spacing_m=0.5,
    lattice_origin="centred",
    lattice_outer_pad_m=0.1,  # unused by the centred lattice
    connectivity=26,
    edge_length="euclidean",
    inside_rule="mean_dot",
    inside_k=16,
    inside_min_fraction=0.0,  # unused by the mean_dot rule
    inside_min_mean_dot_m=1e-3,
    inside_max_mean_distance_m=2.0,
    largest_component=True,
    line_end_tolerance_m=0.02,
    proposal_fallback="pad",
    proposal_pad_m=None,
    proposal_min_extent_factor=AUTHORS_EXTENT_SCALING,  # unused by the pad rule
    object_label_inflation_m=1.0,
    unreachable_nodes="miss",
    class_without_proposals="recall_zero",
    class_without_gt_nodes="miss",
    threshold_comparison="<",
)

PRESETS: dict[str, EvalProtocol] = {"authors": AUTHORS, "tagmap": TAGMAP}
PROTOCOL_NAMES = tuple(PRESETS)
DEFAULT_PROTOCOL = "authors"
OPTION_NAMES = tuple(f.name for f in fields(EvalProtocol) if f.name != "name")

# Each difference between the presets, as the fields it sets (ablations change one at a time).
# "inside test" groups the rule with its own threshold; the other fields of each rule are unused.
DIFFERENCES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("lattice neighbours (6 / 26)", ("connectivity",)),
    ("path length (hops / Euclidean)", ("edge_length",)),
    ("lattice origin (min corner - 0.1 m / centred)", ("lattice_origin",)),
    ("inside-test rule (share of dots >= 0 above 0 / mean dot above 1 mm)", ("inside_rule",)),
    ("inside-test k (10 / 16)", ("inside_k",)),
    ("largest component only (no / yes)", ("largest_component",)),
    ("free-line end tolerance (0 / 2 cm)", ("line_end_tolerance_m",)),
    ("proposal fallback (own voxel / 0.5 m pad)", ("proposal_fallback",)),
    ("unreachable nodes (left out / miss)", ("unreachable_nodes",)),
    ("class without proposals (drops out / recall 0)", ("class_without_proposals",)),
    ("class without labelled nodes (skipped / P2E inf)", ("class_without_gt_nodes",)),
)


def get_protocol(
    name: str | EvalProtocol = DEFAULT_PROTOCOL, options: Mapping[str, object] | None = None
) -> EvalProtocol:
    """A preset by name (``authors`` | ``tagmap``), optionally with some constants changed."""
    if isinstance(name, EvalProtocol):
        proto = name
    else:
        if name not in PRESETS:
            raise InputError(f"--protocol {name!r}: choose one of {', '.join(PROTOCOL_NAMES)}")
        proto = PRESETS[name]
    return proto.with_options(**options) if options else proto  # type: ignore[arg-type]  # checked there


def parse_option(text: str) -> tuple[str, object]:
    """``"connectivity=26"`` -> ("connectivity", 26), typed by the field."""
    if "=" not in text:
        raise InputError(f"--protocol-option {text!r}: write NAME=VALUE (options: {', '.join(OPTION_NAMES)})")
    key, raw = (s.strip() for s in text.split("=", 1))
    if key not in OPTION_NAMES:
        raise InputError(f"--protocol-option {text!r}: unknown option {key!r}; options: {', '.join(OPTION_NAMES)}")
    ref = getattr(AUTHORS, key) if getattr(AUTHORS, key) is not None else getattr(TAGMAP, key)
    try:
        if key == "proposal_pad_m" and raw.lower() in ("none", ""):
            value: object = None
        elif isinstance(ref, bool):
            if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(raw)
            value = raw.lower() in ("true", "1", "yes")
        elif isinstance(ref, int):
            value = int(raw)
        elif isinstance(ref, float) or ref is None:
            value = float(raw)
        else:
            value = raw
    except ValueError:
        raise InputError(f"--protocol-option {text!r}: {raw!r} is not a valid {type(ref).__name__}") from None
    return key, value


def ablation_variants(start: EvalProtocol = AUTHORS, other: EvalProtocol = TAGMAP) -> list[tuple[str, EvalProtocol]]:
    """``start``, then ``start`` with one difference at a time set to ``other``'s value."""
    out = [(start.name, start)]
    for title, keys in DIFFERENCES:
        opts = {k: getattr(other, k) for k in keys}
        if all(getattr(start, k) == v for k, v in opts.items()):
            continue
        out.append((title, start.with_options(**opts)))
    return out
