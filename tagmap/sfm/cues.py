"""Metric scale of a model without depth, from cues that hold in ordinary indoor captures.

Cues (their typical values, spreads and sources are data: ``data/scale_priors.tsv``):

- ``camera_height``: the cameras' median height above the fitted floor (``tagmap.sfm.gravity``)
  against a hand-held capture's typical 1.40 +/- 0.15 m, or ``--camera-height-m`` (a robot knows
  its own; +/- 3 cm); the floor's fitted thickness adds its own share of uncertainty;
- ``floor_to_ceiling``: floor to ceiling where both are seen, against 2.55 +/- 0.20 m.

Each cue gives metres per model unit with a relative (log) uncertainty; they are combined by
inverse-variance weighting in log space, and the combined uncertainty is reported. Object sizes
(doors, tables, fridges, beds) come after tagging and only check the estimate
(``check_object_sizes``: a warning in the manifest, never a change of the poses).

Refused, in one line naming ``--scale`` and ``--assume-metric`` (``ScaleRefusal``): views mostly
downward (aerial), no floor under the cameras (no cue can be fitted), cameras at very different
heights above the lowest surface seen (it is not their floor: a table top seen from close by, a
hillside, stairs), cues that disagree, and a result that would make the scene larger than an
indoor scene.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from tagmap.errors import TagmapError
from tagmap.sfm.gravity import FloorCeiling, Up, up_and_floor

PRIORS_FILE = "scale_priors.tsv"
CAMERA_HEIGHT_GIVEN_SPREAD_M = 0.03  # --camera-height-m: what fitting the floor adds
MAX_DOWNWARD_DEG = 45.0  # median view elevation below this (degrees under the horizon): aerial
MAX_INDOOR_EXTENT_M = 60.0  # a prior-scaled scene wider than this is not an indoor capture
MAX_CUE_DISAGREEMENT_SIGMA = 3.0
# hand-held or robot capture on one floor: the cameras' heights above it vary little (10-90 %
# range at most 0.27 of the median on 7-Scenes and the generated apartments); 2.7 on Sacre Coeur
# (a hillside), 0.72 on the Mip-NeRF kitchen, whose floor is never in view (the table top was taken)
MAX_CAMERA_HEIGHT_SPREAD = 0.6
FIX_HINT = "pass --scale (metres per model unit) or --assume-metric if the model is already in metres"


class ScaleRefusal(TagmapError):
    """No metric scale can be estimated from the model's geometry; the message names the fix."""


@dataclass(frozen=True)
class Prior:
    cue: str
    typical_m: float
    spread_m: float
    use: str  # "scale" | "check"
    tags: tuple[str, ...]
    source: str


@lru_cache(maxsize=1)
def load_priors() -> dict[str, Prior]:
    """``data/scale_priors.tsv`` by cue name."""
    from tagmap.resources import data_dir

    path = data_dir() / PRIORS_FILE
    with open(path, newline="") as fh:
        rows = csv.DictReader((line for line in fh if not line.startswith("#")), delimiter="\t")
        return {
            r["cue"]: Prior(
                r["cue"],
                float(r["typical_m"]),
                float(r["spread_m"]),
                r["use"],
                tuple(t for t in (r["tags"] or "").split("|") if t),
                r["source"],
            )
            for r in rows
        }


@dataclass(frozen=True)
class Cue:
    """One cue: ``measured`` model units against ``typical_m`` metres give ``scale``."""

    name: str
    measured: float
    typical_m: float
    spread_m: float
    measurement_sigma: float = 0.0  # relative error of ``measured`` itself (the fitted floor's thickness)

    @property
    def scale(self) -> float:
        return self.typical_m / self.measured

    @property
    def sigma(self) -> float:  # relative (log) standard deviation: the prior's spread and the measurement's
        return math.hypot(self.spread_m / self.typical_m, self.measurement_sigma)

    def to_dict(self) -> dict[str, Any]:
        return {
            "cue": self.name,
            "measured_units": round(self.measured, 6),
            "typical_m": self.typical_m,
            "spread_m": self.spread_m,
            "measurement_uncertainty": round(self.measurement_sigma, 4),
            "scale": round(self.scale, 6),
            "uncertainty": round(self.sigma, 4),
        }


CUE_WORDS = {"camera_height": "camera height", "floor_to_ceiling": "floor-to-ceiling height"}


@dataclass(frozen=True)
class PriorScale:
    """Metres per model unit from the cues, its relative uncertainty (1 sigma) and what it used."""

    scale: float
    uncertainty: float
    cues: tuple[Cue, ...]
    up: Up
    planes: FloorCeiling
    notes: tuple[str, ...] = field(default_factory=tuple)

    def describe(self) -> str:
        """``0.27 +/- 12 % from camera height and floor-to-ceiling height``."""
        names = [CUE_WORDS.get(c.name, c.name) for c in self.cues]
        return f"{self.scale:.4g} +/- {100 * self.uncertainty:.0f} % from {' and '.join(names)}"

    def to_dict(self) -> dict[str, Any]:
        fc = self.planes
        med = float(np.median(fc.camera_heights))
        return {
            "up": self.up.to_dict(),
            "camera_height_m": None if fc.floor is None else round((med - fc.floor.height) * self.scale, 4),
            "floor_to_ceiling_m": (
                None
                if fc.floor is None or fc.ceiling is None
                else round((fc.ceiling.height - fc.floor.height) * self.scale, 4)
            ),
            "floor_points": None if fc.floor is None else fc.floor.n_points,
            "ceiling_points": None if fc.ceiling is None else fc.ceiling.n_points,
            "notes": list(self.notes),
        }


def combine(cues: list[Cue]) -> tuple[float, float, float]:
    """Inverse-variance mean of the cues' log scales: (scale, relative sigma, worst disagreement
    of one cue with the others in sigmas)."""
    logs = np.array([math.log(c.scale) for c in cues])
    w = np.array([1.0 / c.sigma**2 for c in cues])
    mean = float((w * logs).sum() / w.sum())
    sigma = float(1.0 / math.sqrt(w.sum()))
    worst = 0.0
    for i in range(len(cues)):
        if len(cues) < 2:
            break
        others = np.delete(np.arange(len(cues)), i)
        m = float((w[others] * logs[others]).sum() / w[others].sum())
        s = math.sqrt(cues[i].sigma ** 2 + 1.0 / w[others].sum())
        worst = max(worst, abs(logs[i] - m) / s)
    return math.exp(mean), sigma, worst


def view_elevations_deg(poses: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Elevation of each camera's viewing direction (+z, OpenCV) above the horizon, degrees."""
    forward = np.asarray(poses)[:, :3, 2]
    return np.degrees(np.arcsin(np.clip(forward @ up, -1.0, 1.0)))


def robust_extent(points: np.ndarray, centres: np.ndarray) -> float:
    """The scene's width: the diagonal of the 2-98 % box of its points and camera centres."""
    both = np.concatenate([np.asarray(points).reshape(-1, 3), np.asarray(centres).reshape(-1, 3)])
    if len(both) < 2:
        return 0.0
    lo, hi = np.percentile(both, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo))


def estimate_scale(
    poses: Mapping[str, np.ndarray] | np.ndarray,
    points: np.ndarray,
    where: str,
    camera_height_m: float | None = None,
) -> PriorScale:
    """Metres per unit of a model (camera-to-world ``poses``, ``points``) from its geometry.

    ``where`` names the input in a refusal. Raises ``ScaleRefusal`` (module docstring).
    """
    T = np.stack(list(poses.values())) if isinstance(poses, Mapping) else np.asarray(poses)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centres = T[:, :3, 3]
    up, planes = up_and_floor(T, P)
    elevation = float(np.median(view_elevations_deg(T, up.vector)))
    if elevation < -MAX_DOWNWARD_DEG:
        raise ScaleRefusal(
            f"{where}: the cameras look mostly down (median {-elevation:.0f} degrees below the horizon): an aerial "
            f"or outdoor set, which indoor scale cues do not fit; {FIX_HINT}"
        )
    if planes.floor is None:
        raise ScaleRefusal(
            f"{where}: no floor found under the cameras, so the metric scale cannot be estimated (photos only); "
            f"{FIX_HINT}, or add depth images"
        )
    priors = load_priors()
    heights = planes.camera_heights - planes.floor.height
    cam_h = float(np.median(heights))
    spread = float(np.percentile(heights, 90) - np.percentile(heights, 10)) / max(cam_h, 1e-12)
    if spread > MAX_CAMERA_HEIGHT_SPREAD:
        raise ScaleRefusal(
            f"{where}: the cameras stand at very different heights above the lowest surface seen "
            f"({heights.min() / cam_h:.2f} to {heights.max() / cam_h:.2f} times their median), so it is not the "
            f"floor under a capture (a table top seen from close by, an outdoor set, stairs); {FIX_HINT}"
        )
    # what the measurement adds: the floor's thickness, as a share of the camera height
    measured = planes.floor.thickness / max(cam_h, 1e-12)
    notes = []
    if camera_height_m is not None:
        cues = [Cue("camera_height", cam_h, float(camera_height_m), CAMERA_HEIGHT_GIVEN_SPREAD_M, measured)]
        notes.append(f"camera height {camera_height_m:g} m given (--camera-height-m)")
    else:
        p = priors["camera_height"]
        cues = [Cue("camera_height", cam_h, p.typical_m, p.spread_m, measured)]
    if planes.ceiling is not None:
        p = priors["floor_to_ceiling"]
        span = planes.ceiling.height - planes.floor.height
        cues.append(Cue("floor_to_ceiling", span, p.typical_m, p.spread_m, planes.floor.thickness / span))
    scale, sigma, worst = combine(cues)
    if worst > MAX_CUE_DISAGREEMENT_SIGMA:
        said = ", ".join(f"{CUE_WORDS.get(c.name, c.name)} {c.scale:.3g}" for c in cues)
        raise ScaleRefusal(f"{where}: the scale cues disagree ({said} metres per unit); {FIX_HINT}")
    extent = robust_extent(P, centres) * scale
    if extent > MAX_INDOOR_EXTENT_M:
        raise ScaleRefusal(
            f"{where}: with the scale of an indoor capture ({scale:.3g} from the camera height) the scene would be "
            f"{extent:.0f} m across: an outdoor set, which indoor scale cues do not fit; {FIX_HINT}"
        )
    return PriorScale(scale, sigma, tuple(cues), up, planes, tuple(notes))


CHECK_MAX_FACTOR = 2.5  # object sizes warn when they put the scale off by more than this factor
# frustum-voting boxes are taller than their objects: on 25 7-Scenes colour frames with the scale
# within 3 % the table's and the desk's top boxes were 2.4x the typical table height
CHECK_BOX_INFLATION = 2.0


def check_object_sizes(proposals: Any, up: Any) -> dict[str, Any]:
    """Compare the heights of tagged objects' top proposals (doors, tables, counters, fridges:
    ``use = check`` rows of the priors) with their typical heights. Proposal boxes come from
    frustum voting on a 0.2 m grid and are taller than the objects (CHECK_BOX_INFLATION), so
    ``ratio`` is the median over the objects of box height / (typical height x that inflation):
    1 when the sizes agree with the scale, 4 when the map looks four times too large. Only a
    factor over CHECK_MAX_FACTOR gives a warning; the scale is never changed here.
    ``proposals``: a proposals table; ``up``: the world up (None: not checked)."""
    out: dict[str, Any] = {"objects": [], "ratio": None, "warning": None}
    if up is None or proposals is None or proposals.num_rows == 0:
        return out
    u = np.abs(np.asarray(up, dtype=np.float64))
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    cols = proposals.to_pydict()
    best: dict[str, int] = {}
    for i, tag in enumerate(cols["tag"]):
        if tag not in best or cols["votes"][i] > cols["votes"][best[tag]]:
            best[tag] = i
    ratios = []
    for prior in load_priors().values():
        if prior.use != "check":
            continue
        for tag in prior.tags:
            if tag not in best:
                continue
            i = best[tag]
            ext = np.array([cols[f"{a}max"][i] - cols[f"{a}min"][i] for a in "xyz"], dtype=np.float64)
            height = float(ext @ u)  # the box's extent along up
            ratio = height / (prior.typical_m * CHECK_BOX_INFLATION)
            ratios.append(ratio)
            out["objects"].append(
                {
                    "cue": prior.cue,
                    "tag": tag,
                    "proposal_id": cols["proposal_id"][i],
                    "height_m": round(height, 3),
                    "typical_m": prior.typical_m,
                    "ratio": round(ratio, 3),
                }
            )
    if ratios:
        ratio = float(np.exp(np.median(np.log(ratios))))
        out["ratio"] = round(ratio, 3)
        if not 1 / CHECK_MAX_FACTOR <= ratio <= CHECK_MAX_FACTOR:
            said = ", ".join(f"{o['tag']} {o['height_m']:.2f} m" for o in out["objects"][:4])
            out["warning"] = (
                f"object heights ({said}) are {ratio:.2g}x what the metric scale leads to expect: the scale may be off "
                "by that factor; check it or pass --scale"
            )
    return out
