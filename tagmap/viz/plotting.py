"""The one plotting module (matplotlib, Agg backend): top-down pictures of maps (``tagmap topdown``
and the demo picture) and the evaluation plots (precision/recall curves with a legend, memory
plots with byte axes). Every figure is written atomically as PNG.

A top-down picture is an orthographic view along the world's up vector: mesh surface samples are
sliced by height above the floor (floor in light grey, 0.25 m to 1.9 m above it, i.e. walls and
furniture, in dark grey), proposals are the outlines of their boxes seen from above, viewpoints
are dots with their viewing direction, the pose graph is thin lines, a path from ``tagmap ask
--json`` is a magenta line ending at the goal (a star), and a scale bar gives metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FLOOR_BAND_M = 0.25  # up to this height above the floor: floor
OBSTACLE_TOP_M = 1.9  # from FLOOR_BAND_M to this: walls and furniture (the ceiling is left out)
SCENE_COLOUR_MIN_STD = 0.02  # mesh colours varying less than this are one paint, not the scene's
OBSTACLE_SHADE = 0.6  # scene colours above the floor band are darkened by this (the floor plan still reads)
TAG_COLOURS = (
    "tab:orange",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:cyan",
    "tab:olive",
    "tab:red",
    "tab:gray",
)  # green is the pose graph


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as PNG atomically and close it."""
    from tagmap.mapdir.atomic import save_figure_atomic

    plt = _pyplot()
    save_figure_atomic(fig, path)
    plt.close(fig)
    return Path(path)


# --- byte axes ---------------------------------------------------------------------------------------------
def human_bytes(n: float) -> str:
    """Decimal units, as on a log axis with ticks at powers of ten: 1 kB = 1000 B."""
    n = float(n)
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if (unit == "B" or n == round(n)) else f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:g} TB"


def bytes_axis(axis: Any) -> None:
    """Label a (log) axis in bytes: ticks at powers of ten, written 1 kB, 10 MB, ..."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10.0, numticks=30))
    axis.set_major_formatter(FuncFormatter(lambda v, _pos: human_bytes(v)))
    axis.set_minor_formatter(NullFormatter())


# --- evaluation plots ----------------------------------------------------------------------------------------
def plot_precision_recall(report: Mapping, path: str | Path) -> Path:
    """Mean precision and recall against the threshold (per-class curves faint), with the paper's
    Tag Map row dashed; a legend names every line."""
    plt = _pyplot()
    ts = report["thresholds_m"]
    keys = [str(float(t)) for t in ts]
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=110)
    for metric, colour in (("precision", "tab:blue"), ("recall", "tab:orange")):
        per_class: dict[str, list] = {}
        for k in keys:
            for c, v in report[metric][k]["per_class"].items():
                per_class.setdefault(c, []).append(v)
        first = True
        for vals in per_class.values():
            if len(vals) == len(keys):
                ax.plot(
                    ts,
                    [float("nan") if v is None else v for v in vals],
                    color=colour,
                    alpha=0.12,
                    lw=1,
                    label=f"{metric}, one class" if first else None,
                )
                first = False
        means = [report[metric][k]["mean"] for k in keys]
        ax.plot(
            ts, [float("nan") if m is None else m for m in means], "o-", color=colour, lw=2, label=f"{metric} (mean)"
        )
        paper = report.get("paper_tag_map", {}).get(metric)
        if paper:
            ax.plot(ts, [paper.get(k, float("nan")) for k in keys], "--", color=colour, lw=1, label=f"{metric}, paper")
    ax.set_xlabel("threshold [m]")
    ax.set_ylabel("share")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{report['kind']}: precision (P2E < t) and recall (E2P < t)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, path)


def plot_memory(rows: Sequence[Any], path: str | Path) -> Path:
    """Bytes of a tag map against embedding maps over scene size (paper figure 5); ``rows`` have
    the attributes of ``tagmap.evaluation.memory.MemoryRow``. Both axes are logarithmic, the y
    axis is labelled in bytes."""
    plt = _pyplot()
    rows = sorted(rows, key=lambda r: r.scene_volume_m3)
    x = [r.scene_volume_m3 for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=110)
    for attr, label, style in (
        ("openscene_bytes", "OpenScene-style (768 fp16 / point)", "s-"),
        ("openmask3d_bytes", "OpenMask3D-style (768 fp16 + mask / instance)", "^-"),
        ("tag_map_memory_bytes", "tag map (in memory)", "o-"),
        ("tag_map_disk_bytes", "tag map (Parquet on disk)", "o--"),
    ):
        ax.plot(x, [getattr(r, attr) for r in rows], style, label=label, ms=4)
    ax.set_xscale("log")
    ax.set_yscale("log")
    bytes_axis(ax.yaxis)
    ax.set_xlabel("scene size: voxel volume at 0.2 m [m³]")
    ax.set_ylabel("memory [bytes, 1 kB = 1000 B]")
    ax.set_title("Map memory over scene size")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, path)


# --- top-down pictures -----------------------------------------------------------------------------------------
@dataclass
class Outline:
    """An extra box drawn from above: a room, or a ground-truth object (dashed)."""

    box: Sequence[float]  # xmin, ymin, zmin, xmax, ymax, zmax
    label: str | None = None
    colour: str = "0.3"
    style: str = ":"
    width: float = 0.8
    label_inside_top: bool = False


@dataclass
class TopdownOptions:
    tags: Sequence[str] = ()
    ask: Any = None  # scene.AskResult
    max_proposals: int | None = None  # per tag (None: all)
    outlines: Sequence[Outline] = ()
    title: str | None = None
    max_points: int = 400_000
    show_graph: bool = True
    tag_legend: Mapping[str, str] = field(default_factory=dict)  # tag -> legend text


def nice_length(span_m: float) -> float:
    """A scale-bar length near a fifth of ``span_m``: 1, 2 or 5 times a power of ten."""
    target = max(span_m / 5.0, 1e-3)
    k = math.floor(math.log10(target))
    for m in (5, 2, 1):
        if m * 10**k <= target:
            return float(m * 10**k)
    return float(10**k)


def _axis_name(e: np.ndarray) -> str:
    for i, name in enumerate("xyz"):
        if abs(abs(e[i]) - 1.0) < 1e-9:
            return f"{'-' if e[i] < 0 else ''}{name} (m)"
    return "m along [" + ", ".join(f"{v:.2f}" for v in e) + "]"


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2D points, monotone chain."""
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) < 3:
        return pts
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def floor_height(heights: np.ndarray) -> float:
    """The floor: the 2nd percentile of surface heights (robust to a few points below it)."""
    return float(np.percentile(heights, 2.0)) if len(heights) else 0.0


def _paint_scene_colours(img: np.ndarray, ij: np.ndarray, rel: np.ndarray, colours: np.ndarray) -> None:
    """Each cell takes the colour of its highest sample up to OBSTACLE_TOP_M (what is seen from
    above), darkened to OBSTACLE_SHADE where that sample is above the floor band."""
    from scipy.ndimage import binary_closing, grey_dilation

    sel = np.flatnonzero(rel <= OBSTACLE_TOP_M)
    order = sel[np.argsort(rel[sel], kind="stable")]  # later (higher) samples overwrite lower ones
    shape = img.shape[:2]
    seen = np.zeros(shape, dtype=bool)
    top = np.full(shape, -np.inf)
    rgb = np.ones(shape + (3,))
    r, c = ij[order, 1], ij[order, 0]
    rgb[r, c] = colours[order] * np.where(rel[order, None] >= FLOOR_BAND_M, OBSTACLE_SHADE, 1.0)
    top[r, c] = rel[order]
    seen[r, c] = True
    filled = binary_closing(seen, iterations=1) & ~seen  # close the gaps between samples
    if filled.any():
        for k in range(3):
            rgb[..., k] = np.where(filled, grey_dilation(np.where(seen, rgb[..., k], 0.0), size=3), rgb[..., k])
    img[seen | filled] = np.clip(rgb[seen | filled], 0.0, 1.0)


def draw_topdown(ax: Any, scene: Any, options: TopdownOptions) -> dict:
    """Draw a map from above into ``ax``; returns what was drawn (counts, up, floor height)."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Polygon

    from tagmap.viz.scene import box_corners, up_basis

    up = scene.world_up()
    B = up_basis(up.vector)
    e1, e2, u = B
    proj = lambda p: np.asarray(p, dtype=np.float64).reshape(-1, 3) @ B[:2].T  # noqa: E731
    info: dict = {"up": list(up.vector), "up_known": up.known, "up_source": up.source}
    vt = scene.viewpoints
    centres = vt.camera_centers
    extent_pts = [proj(centres)] if len(centres) else []

    samples = scene.surface_samples(options.max_points)
    pts, colours = samples if samples is not None else (None, None)
    if colours is not None and float(colours.std(axis=0).max()) < SCENE_COLOUR_MIN_STD:
        colours = None  # one painted colour, not the scene's: the grey floor plan reads better
    if pts is not None and len(pts):
        h = pts @ u
        floor = floor_height(h)
        rel = h - floor
        xy = proj(pts)
        extent_pts.append(xy)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        cell = max(0.03, float(np.max(hi - lo)) / 350.0)
        shape = (int((hi[1] - lo[1]) / cell) + 1, int((hi[0] - lo[0]) / cell) + 1)
        ij = np.floor((xy - lo) / cell).astype(np.int64)
        from scipy.ndimage import binary_closing

        img = np.ones(shape + (3,))
        if colours is None:
            for sel, grey in ((rel < FLOOR_BAND_M, 0.88), ((rel >= FLOOR_BAND_M) & (rel <= OBSTACLE_TOP_M), 0.35)):
                mask = np.zeros(shape, dtype=bool)
                mask[ij[sel, 1], ij[sel, 0]] = True
                img[binary_closing(mask, iterations=1) | mask] = grey  # close the gaps between samples
        else:
            _paint_scene_colours(img, ij, rel, colours)
        ax.imshow(
            img,
            origin="lower",
            extent=(lo[0], lo[0] + shape[1] * cell, lo[1], lo[1] + shape[0] * cell),
            interpolation="nearest",
            zorder=0,
        )
        if colours is None:
            ax.plot([], [], "s", color="0.35", ms=6, label=f"mesh {FLOOR_BAND_M:g}-{OBSTACLE_TOP_M:g} m above floor")
            ax.plot([], [], "s", color="0.88", ms=6, label="floor")
        else:
            ax.plot(
                [],
                [],
                "s",
                color="0.5",
                ms=6,
                label=f"scene colours from above (to {OBSTACLE_TOP_M:g} m; darker: above the floor)",
            )
        info["scene_colours"] = colours is not None
        info.update(floor_height_m=floor, n_surface_points=int(len(pts)))

    for o in options.outlines:
        poly = _hull(proj(box_corners(o.box)))
        ax.add_patch(Polygon(poly, closed=True, fill=False, ec=o.colour, lw=o.width, ls=o.style, zorder=2))
        if o.label:
            top = poly[:, 1].max() if o.label_inside_top else poly[:, 1].min()
            ax.text(
                poly[:, 0].mean(),
                top - 0.25 if o.label_inside_top else top,
                _shown(o.label),
                ha="center",
                va="top",
                fontsize=9,
                color=o.colour,
                zorder=2,
                parse_math=False,  # a name's "$...$" is text, not maths
            )

    graph = scene.pose_graph() if options.show_graph else None
    if graph is not None and len(graph[1]):
        pos, edges = graph
        segs = proj(pos)[edges]
        ax.add_collection(
            LineCollection(
                segs,
                colors="tab:green",
                linewidths=0.5,
                alpha=0.45,
                zorder=3,
                label=f"pose graph ({len(pos)} nodes, {len(edges)} edges)",
            )
        )
        info["n_graph_edges"] = int(len(edges))

    if len(centres):
        c = proj(centres)
        kept = vt.kept
        ax.plot(c[:, 0], c[:, 1], "-", c="tab:blue", lw=0.6, alpha=0.45, zorder=4)
        ax.scatter(c[kept, 0], c[kept, 1], s=10, c="tab:blue", label=f"camera (kept, {int(kept.sum())})", zorder=5)
        forward = proj(vt.T_world_cam[:, :3, 2])  # optical axes seen from above
        norm = np.linalg.norm(forward, axis=1, keepdims=True)
        forward = np.where(norm > 1e-9, forward / np.maximum(norm, 1e-9), 0.0)
        span = float(np.ptp(np.concatenate(extent_pts), axis=0).max()) if extent_pts else 1.0
        ax.quiver(
            c[kept, 0],
            c[kept, 1],
            forward[kept, 0],
            forward[kept, 1],
            color="tab:blue",
            angles="xy",
            scale_units="xy",
            scale=1.0 / max(0.03 * span, 0.05),
            width=0.002,
            alpha=0.6,
            zorder=5,
        )
        if (~kept).any():
            ax.scatter(
                c[~kept, 0],
                c[~kept, 1],
                s=18,
                marker="x",
                c="tab:red",
                label=f"camera (dropped by a filter, {int((~kept).sum())})",
                zorder=5,
            )
        info["n_viewpoints"] = int(len(c))

    n_boxes = 0
    for tag, colour in zip(options.tags, _cycle(TAG_COLOURS)):
        props = scene.proposals(tag)
        if options.max_proposals is not None:
            props = props[: options.max_proposals]
        for k, p in enumerate(props):
            poly = _hull(proj(box_corners(p.box)))
            label = options.tag_legend.get(tag) if k == 0 else None
            if k == 0 and label is None:
                label = f"{_shown(tag)}: {len(props)} proposal{'s' if len(props) != 1 else ''} (label: id, votes)"
            ax.add_patch(
                Polygon(
                    poly,
                    closed=True,
                    fc=colour,
                    alpha=0.25 if k == 0 else 0.12,
                    ec=colour,
                    lw=2 if k == 0 else 1,
                    zorder=6,
                    label=label,
                )
            )
            ax.text(
                poly[:, 0].min(),
                poly[:, 1].max(),
                f"{_shown(p.proposal_id)} ({p.votes})",
                fontsize=7,
                color=colour,
                va="bottom",
                ha="left",
                zorder=7,
                parse_math=False,
            )
            extent_pts.append(poly)
            n_boxes += 1
    info["n_boxes"] = n_boxes

    ask = options.ask
    if ask is not None:
        if ask.path_points is not None and len(ask.path_points):
            q = proj(ask.path_points)
            length = f", {ask.path_length_m:.1f} m" if ask.path_length_m is not None else ""
            ax.plot(q[:, 0], q[:, 1], "-o", c="magenta", lw=2, ms=3, zorder=8, label=f"path{length}")
            extent_pts.append(q)
        goal = ask.goal
        if goal:
            if goal.get("box") is not None:
                poly = _hull(proj(box_corners(goal["box"])))
                ax.add_patch(Polygon(poly, closed=True, fill=False, ec="magenta", lw=2.5, zorder=8))
                extent_pts.append(poly)
            if goal.get("point") is not None:
                g = proj(goal["point"])[0]
                ax.plot(
                    [g[0]],
                    [g[1]],
                    "*",
                    c="magenta",
                    ms=16,
                    mec="k",
                    zorder=9,
                    label=f"goal: {_shown(goal.get('proposal_id') or goal.get('tag') or '')}",
                )
        info["has_path"] = ask.path_points is not None

    if extent_pts:
        allp = np.concatenate([np.asarray(p).reshape(-1, 2) for p in extent_pts])
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        pad = 0.05 * max(float(np.max(hi - lo)), 1.0)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        span = float(np.max(hi - lo)) + 2 * pad
    else:
        span = 1.0
    ax.set_aspect("equal")
    ax.set_xlabel(_axis_name(e1))
    ax.set_ylabel(_axis_name(e2))
    bar_m = nice_length(span)
    _scale_bar(ax, bar_m)
    info["scale_bar_m"] = bar_m
    return info


def _shown(text: Any) -> str:
    """A name as the picture shows it: control characters as escapes (a PNG has no terminal to
    steer, but a missing glyph says nothing); ``$`` stays text (the texts do not parse maths)."""
    from tagmap.names import printable

    return printable(text, quote=False)


def _scale_bar(ax: Any, length_m: float) -> None:
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    label = f"{length_m:g} m" if length_m >= 1 else f"{length_m * 100:g} cm"
    ax.add_artist(
        AnchoredSizeBar(
            ax.transData,
            length_m,
            label,
            "lower right",
            pad=0.6,
            sep=4,
            frameon=True,
            size_vertical=length_m / 40,
            color="black",
            fontproperties={"size": 9},
        )
    )


def _cycle(items: Sequence[str]) -> Iterable[str]:
    while True:
        yield from items


def topdown_figure(scene: Any, options: TopdownOptions) -> tuple[Any, dict]:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    info = draw_topdown(ax, scene, options)
    up = scene.world_up()
    title = (
        options.title
        or f"{_shown(scene.name)}: top-down view ({len(scene.viewpoints)} views, "
        f"{int(scene.viewpoints.kept.sum())} kept)"
    )
    sub = "up from the manifest" if up.known else "up estimated from " + up.source
    ax.set_title(f"{title}\n{sub}", fontsize=10, parse_math=False)  # tags and folder names are text, not maths
    for text in ax.legend(loc="upper left", fontsize=7, framealpha=0.9).get_texts():
        text.set_parse_math(False)
    fig.tight_layout()
    return fig, info


def write_topdown(scene: Any, path: str | Path, options: TopdownOptions | None = None) -> dict:
    """Write the top-down PNG of ``scene`` (a ``MapScene``); returns what was drawn."""
    fig, info = topdown_figure(scene, options or TopdownOptions())
    save(fig, path)
    info["path"] = str(path)
    return info
