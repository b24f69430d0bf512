"""``tagmap view``: one self-contained HTML file that shows a map in any browser, offline.

The file embeds plotly.js from the installed ``plotly`` Python package (its ``plotly.min.js``),
the page's own script and style (``viewer.js``, ``viewer.css`` beside this module) and the map's
data as one JSON block: the mesh decimated to a budget (at most ``MAX_TRIANGLES`` triangles and
``MAX_HTML_BYTES`` for the whole file; the mesh is decimated further until the file fits), every
tag with its viewpoint count, proposals and frusta (at most ``MAX_FRUSTA_PER_TAG`` per tag), the
cameras, the pose graph, and optionally the goal and path of a ``tagmap ask --json`` answer.
Binary arrays travel as base64 (float32 positions, uint32 indices, uint8 colours). No CDN, no
server: it opens from disk with ``file://``.

The initial tag is the URL fragment ``#tag=NAME`` when present, else ``--tag``, else the goal's
tag of ``--path``, else the most-seen tag that has a region. JavaScript errors (``window.onerror``,
unhandled rejections, ``console.error``) are written into ``#js-errors`` so a headless browser's
``--dump-dom`` shows them.
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

import tagmap
from tagmap.errors import InputError, TagmapError
from tagmap.viz.scene import FRUSTUM_DEPTH_M, MAX_FRUSTA_PER_TAG, AskResult, MapScene, frustum_corners, up_basis

MAX_TRIANGLES = 200_000
MAX_HTML_BYTES = 20_000_000
HERE = Path(__file__).resolve().parent

ERROR_HOOK = """
window.__tagmapErrors = [];
(function () {
  function show() {
    var el = document.getElementById("js-errors");
    if (el) el.textContent = window.__tagmapErrors.join("\\n");
  }
  window.__tagmapReport = function (msg) { window.__tagmapErrors.push(String(msg)); show(); };
  window.onerror = function (message, source, line, col) {
    window.__tagmapReport("error: " + message + " (" + (source || "inline") + ":" + line + ":" + col + ")");
  };
  window.addEventListener("unhandledrejection", function (e) {
    var r = e.reason; window.__tagmapReport("unhandled rejection: " + (r && r.message ? r.message : r));
  });
  var original = console.error;
  console.error = function () {
    window.__tagmapReport("console.error: " + Array.prototype.map.call(arguments, String).join(" "));
    return original.apply(console, arguments);
  };
  document.addEventListener("DOMContentLoaded", show);
})();
"""


def plotly_js() -> tuple[str, str]:
    """(plotly.min.js source, plotly version) from the installed ``plotly`` package."""
    try:
        import plotly
    except ImportError:
        raise TagmapError("tagmap view needs the plotly package: pip install plotly (see requirements.txt)") from None
    path = Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise TagmapError(f"{path}: not found; reinstall plotly (pip install --force-reinstall plotly)")
    return path.read_text(encoding="utf-8"), getattr(plotly, "__version__", "?")


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _round(v: float, nd: int = 4) -> float:
    return float(round(float(v), nd))


def initial_tag(scene: MapScene, tag: str | None, ask: AskResult | None, props: dict) -> str | None:
    if tag:
        resolved = scene.require_tag(tag)
        if resolved not in scene.tag_counts():
            raise InputError(
                f"--tag {tag!r}: only viewpoints dropped by a filter saw it, so it has no region "
                "and is not listed; pick another tag (tagmap tags MAP)"
            )
        return resolved
    if ask is not None and ask.goal and ask.goal.get("tag"):
        goal_tag = scene.resolve_tag(str(ask.goal["tag"]))
        if goal_tag:
            return goal_tag
    counts = scene.tag_counts()
    for t in counts:
        if props.get(t):
            return t
    return next(iter(counts), None)


def view_data(
    scene: MapScene,
    tag: str | None = None,
    ask: AskResult | None = None,
    max_triangles: int = MAX_TRIANGLES,
    frustum_depth_m: float = FRUSTUM_DEPTH_M,
    max_frusta: int = MAX_FRUSTA_PER_TAG,
    progress: bool = False,
) -> dict:
    """The JSON document the page reads (without the mesh: ``mesh_block`` adds it)."""
    counts = scene.tag_counts()
    props = scene.all_proposals(list(counts), progress=progress)
    first = initial_tag(scene, tag, ask, props)
    vt = scene.viewpoints
    # frusta: the union of every tag's (capped) kept viewpoints, stored once
    per_tag_rows: dict[str, tuple[np.ndarray, int]] = {}
    union: dict[int, int] = {}
    for t in counts:
        rows, n_all = scene.frusta_rows(t, max_frusta)
        per_tag_rows[t] = (rows, n_all)
        for r in rows:
            union.setdefault(int(r), len(union))
    union_rows = np.array(sorted(union, key=lambda r: union[r]), dtype=np.int64)
    corners = frustum_corners(vt, union_rows, frustum_depth_m) if len(union_rows) else np.zeros((0, 5, 3))
    tags = []
    for t, n in counts.items():
        rows, n_all = per_tag_rows[t]
        plist = [
            [p.proposal_id, int(p.votes), _round(p.level, 3), *[_round(v) for v in p.box]] for p in props.get(t, [])
        ]
        tags.append([t, int(n), plist, [union[int(r)] for r in rows], int(n_all)])
    up = scene.world_up()
    B = up_basis(up.vector)
    eye = -1.5 * B[0] - 1.5 * B[1] + 1.4 * B[2]  # from a corner, above
    graph = scene.pose_graph()
    data: dict[str, Any] = {
        "title": scene.name,
        "map_dir": str(scene.map_dir.resolve()),
        "tagmap_version": tagmap.__version__,
        "up": [float(v) for v in up.vector],
        "up_known": up.known,
        "up_source": up.source,
        "eye": [float(v) for v in eye],
        "initial_tag": first,
        "budget": {
            "max_triangles": int(max_triangles),
            "max_html_bytes": MAX_HTML_BYTES,
            "max_frusta_per_tag": int(max_frusta),
            "frustum_depth_m": float(frustum_depth_m),
        },
        "cameras": {
            "n": int(len(vt)),
            "centres": _b64(vt.camera_centers, np.float32),
            "ids": [str(v) for v in vt.viewpoint_id],
            "n_kept": int(vt.kept.sum()),
        },
        "frusta": {
            "n": int(len(union_rows)),
            "corners": _b64(corners.reshape(-1, 3), np.float32),
            "viewpoint_ids": [str(vt.viewpoint_id[r]) for r in union_rows],
        },
        "tags": tags,
        "graph": None
        if graph is None or not len(graph[0])
        else {"nodes": _b64(graph[0], np.float32), "edges": _b64(graph[1], np.uint32)},
        "ask": None,
        "mesh": None,
    }
    if ask is not None:
        data["ask"] = {
            "query": ask.query,
            "goal": _finite(ask.goal),
            "length_m": _finite(ask.path_length_m),
            "path": None if ask.path_points is None else np.round(ask.path_points, 4).tolist(),
        }
    return data


def _finite(obj: Any) -> Any:
    """``obj`` with NaN and infinities as None (the page's JSON has no NaN; Python's json writes it)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def mesh_block(scene: MapScene, max_triangles: int) -> dict | None:
    mesh = scene.mesh_arrays(max_triangles)
    if mesh is None:
        return None
    colors = None if mesh.colors is None else _b64(np.clip(np.round(mesh.colors * 255), 0, 255), np.uint8)
    return {
        "n_vertices": int(len(mesh.vertices)),
        "n_triangles": int(mesh.n_triangles),
        "n_triangles_original": int(mesh.n_triangles_original),
        "positions": _b64(mesh.vertices, np.float32),
        "indices": _b64(mesh.triangles, np.uint32),
        "colors": colors,
    }


def _script_json(doc: dict) -> str:
    """The data block's text: JSON in which no ``<`` is left (``\\u003c``, still the same JSON),
    so no tag, path or answer can close the script element or open a comment (``</script``,
    ``<!--``)."""
    text = json.dumps(doc, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return text.replace("<", "\\u003c")


def render_page(data: dict, plotly_source: str, plotly_version: str) -> str:
    js = (HERE / "viewer.js").read_text(encoding="utf-8")
    css = (HERE / "viewer.css").read_text(encoding="utf-8")
    title = html.escape(f"tag map: {data['title']}")
    mesh = data.get("mesh")
    mesh_note = (
        "no mesh" if mesh is None else (f"mesh {mesh['n_triangles']:,} of {mesh['n_triangles_original']:,} triangles")
    )
    up_note = "up from the manifest" if data["up_known"] else f"up estimated from {data['up_source']}"
    meta = html.escape(
        f"{data['cameras']['n']} viewpoints ({data['cameras']['n_kept']} kept), {len(data['tags'])} tags; "
        f"{mesh_note}; {up_note}. tagmap {data['tagmap_version']}, plotly.js {plotly_version}."
    )
    budget = data["budget"]
    legend = html.escape(
        f"Boxes: the tag's region proposals, coloured by votes (pale yellow: fewest, red: most), labelled with "
        f"their ids. Blue: frusta of the viewpoints that saw the tag (at most {budget['max_frusta_per_tag']}, "
        f"drawn {budget['frustum_depth_m']:g} m deep). Green: pose graph. Magenta: path and goal. "
        f"Link to a tag with #tag=NAME."
    )
    parts = [
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{title}</title>\n<style>\n{css}</style>\n",
        f"<script>{ERROR_HOOK}</script>\n",
        f"<script>/* plotly.js {plotly_version}, from the plotly Python package (MIT licence) */\n",
        plotly_source,
        "\n</script>\n</head>\n<body>\n",
        '<div id="side"><header>',
        f'<h1>{html.escape(data["title"])}</h1><div class="meta">{meta}</div></header>',
        '<input id="tag-search" type="search" placeholder="search tags" autocomplete="off">',
        '<div id="notice"></div><ul id="tag-list"></ul><div id="tag-detail"></div>',
        f'<div id="legend">{legend}</div></div>\n',
        '<div id="main"><div id="plot"></div><div id="status" data-rendered="0"></div>',
        '<pre id="js-errors"></pre></div>\n',
        '<script type="application/json" id="tagmap-data">',
        _script_json(data),
        "</script>\n",
        f"<script>\n{js}</script>\n</body></html>\n",
    ]
    return "".join(parts)


def build_view(
    scene: MapScene,
    tag: str | None = None,
    ask: AskResult | None = None,
    max_triangles: int = MAX_TRIANGLES,
    max_bytes: int = MAX_HTML_BYTES,
    frustum_depth_m: float = FRUSTUM_DEPTH_M,
    progress: bool = False,
) -> tuple[str, dict]:
    """(page, info): the page fits ``max_bytes`` (UTF-8) with the mesh at most ``max_triangles``."""
    if max_triangles < 0:
        raise TagmapError(f"--max-triangles must be >= 0 (got {max_triangles})")
    source, version = plotly_js()
    data = view_data(scene, tag, ask, max_triangles, frustum_depth_m, progress=progress)
    page = render_page(data, source, version)
    base = len(page.encode("utf-8"))
    if base > max_bytes:
        raise TagmapError(
            f"the view of {scene.map_dir} is {base / 1e6:.1f} MB without its mesh, over the "
            f"{max_bytes / 1e6:.0f} MB budget; the map has too many tags or viewpoints to view whole"
        )
    budget = max_triangles
    for _ in range(6):
        data["mesh"] = mesh_block(scene, budget) if budget > 0 else None
        page = render_page(data, source, version)
        size = len(page.encode("utf-8"))
        if size <= max_bytes or data["mesh"] is None:
            break
        mesh_bytes = size - base
        budget = int(data["mesh"]["n_triangles"] * 0.9 * (max_bytes - base) / max(mesh_bytes, 1))
        data["budget"]["max_triangles"] = budget
    else:
        data["mesh"] = None
        page = render_page(data, source, version)
        size = len(page.encode("utf-8"))
    mesh = data["mesh"]
    info = {
        "bytes": size,
        "max_bytes": max_bytes,
        "max_triangles": max_triangles,
        "n_triangles": 0 if mesh is None else mesh["n_triangles"],
        "n_triangles_original": None if mesh is None else mesh["n_triangles_original"],
        "n_tags": len(data["tags"]),
        "initial_tag": data["initial_tag"],
        "up": data["up"],
        "up_known": data["up_known"],
        "plotly_version": version,
    }
    return page, info


def write_view(scene: MapScene, path: str | os.PathLike, **kw) -> dict:
    """Write the page atomically; returns ``build_view``'s info plus ``path``."""
    from tagmap.mapdir.atomic import write_text_atomic

    page, info = build_view(scene, **kw)
    write_text_atomic(path, page)
    info["path"] = str(path)
    return info
