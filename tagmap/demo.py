"""`make demo`: the whole pipeline on the project's procedural apartment, and a picture of it.

    python -m tagmap.demo [--out-dir demo_out] [--seed 0] [--rooms 3] [--frames 60] [--orbit-m 1.5] [--luigi]

1. generates a small apartment (named rooms, furniture with class names and boxes, textured
   walls) and renders a walk-through into a label-carrying scene folder (RGB, depth, instance
   ids, poses) under ``OUT/scene`` (kept when it already matches the arguments);
2. builds the map with ``tagmap.driver.build_map`` (the pipeline's stages in plain Python;
   ``--luigi`` runs ``BuildTagMap`` through Luigi instead) with ``--poses sfm-aligned``: SfM on
   the images with the scale fitted to depth (every stage really runs), then a similarity fit onto
   the rendered poses so the map is in the scene's frame, and the ``labels`` tagger (instance ids
   -> class names);
3. prints the tags, localizes two objects and a room through the tool API (``tagmap.tools``):
   the objects with surface-aware voting (``--voting surface``: a view votes only the voxels near
   the surface it saw, from the map's per-viewpoint depth grids; this gives the tight boxes), the
   room with the map's own proposals (the defaults: rooms inferred from the objects, one
   room-sized box per vote peak), and the walk between the two objects on the pose graph;
4. writes ``OUT/demo.png``: top-down view of the mesh, the rooms, the camera path (kept and
   dropped views), the two objects' best boxes with their ground-truth boxes (dashed), the room's
   proposal, and the walk between the objects;
5. ends with ``OUT/view.html`` (``tagmap view``: the 3D viewer, one offline file) and
   ``OUT/topdown.png`` (``tagmap topdown``) and prints where they are.

Takes one to a few minutes on 2 cores. The map itself is ``OUT/map`` (a normal map directory:
``tagmap tags OUT/map``, ``tagmap localize OUT/map fridge``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np


def _scene_matches(scene_dir: Path, want: dict) -> bool:
    """True when the scene folder exists and was generated with these arguments."""
    meta = scene_dir / "scene.json"
    if not (scene_dir / "cameras.json").exists() or not meta.exists():
        return False
    try:
        return json.loads((scene_dir / ".demo-args.json").read_text()) == want
    except (OSError, json.JSONDecodeError):
        return False


def generate(scene_dir: Path, seed: int, rooms: int, frames: int, width: int, height: int, orbit: float = 1.5) -> Path:
    """The procedural scene folder (re-generated only when the arguments changed)."""
    from tagmap.scenes.procedural import generate_scene

    want = {"seed": seed, "rooms": rooms, "frames": frames, "width": width, "height": height, "orbit": orbit}
    if _scene_matches(scene_dir, want):
        print(f"scene: {scene_dir} (already generated)")
        return scene_dir
    from tagmap.scenes.scene_folder import GENERATED_MARKER

    if (scene_dir / ".demo-args.json").is_file() and not (scene_dir / GENERATED_MARKER).is_file():
        # a scene an earlier version of this demo made (before generators wrote their marker): ours
        shutil.rmtree(scene_dir)
    t0 = time.perf_counter()
    generate_scene(scene_dir, seed=seed, n_rooms=rooms, n_frames=frames, width=width, height=height, max_orbit_m=orbit)
    (scene_dir / ".demo-args.json").write_text(json.dumps(want))
    print(f"scene: {scene_dir} ({frames} frames {width}x{height}, {rooms} rooms) in {time.perf_counter() - t0:.0f} s")
    return scene_dir


DEMO_OPTIONS = {"poses": "sfm-aligned", "tagger": "labels", "tagger_threads": 1}
# The demo's object boxes: surface-aware voting on top of the defaults (docs/localization.md). The
# map's proposals.parquet keeps the defaults (frustum voting), which score best under the
# authors' protocol but give boxes about as large as the paper's; surface voting with each peak's
# top cluster (peak_extent 1) gives the smallest boxes (docs/evaluation.md, "Fidelity").
OBJECT_BOX_OPTIONS = {"voting": "surface", "peak_extent": 1.0}
ROOM_PREFERENCE = ("kitchen", "living room", "bedroom", "bathroom", "office", "dining room")


def build_demo_map(scene_dir: Path, map_dir: Path, use_luigi: bool = False, workers: int = 1) -> None:
    """Build the map: SfM aligned to the rendered poses, the labels tagger.

    By default with ``tagmap.driver.build_map`` (plain Python, the same stage folders as the
    pipeline); ``use_luigi`` runs ``luigi --module pipeline BuildTagMap`` in a subprocess instead
    (the library itself never imports Luigi).
    """
    t0 = time.perf_counter()
    if use_luigi:
        import subprocess

        flags = [x for name, value in DEMO_OPTIONS.items() for x in (f"--{name.replace('_', '-')}", str(value))]
        command = [
            str(Path(sys.executable).with_name("luigi")),
            "--module",
            "pipeline",
            "BuildTagMap",
            "--scene-dir",
            str(scene_dir),
            "--out-dir",
            str(map_dir),
            *flags,
            "--workers",
            str(workers),
            "--local-scheduler",
            "--log-level",
            "WARNING",
        ]
        if subprocess.run(command).returncode != 0:
            raise SystemExit("demo: BuildTagMap failed (see the lines above)")
    else:
        from tagmap.driver import build_map as build
        from tagmap.errors import TagmapError
        from tagmap.stages.options import BuildOptions

        try:
            build(scene_dir, map_dir, BuildOptions.from_flat(DEMO_OPTIONS))
        except TagmapError as exc:
            raise SystemExit(f"demo: the build failed: {exc}") from None
    print(f"map: {map_dir} in {time.perf_counter() - t0:.0f} s")


def pick_tags(tools, instances: list[dict], n: int = 2, candidates: int = 8) -> list[str]:
    """Two object tags to draw: of the ``candidates`` object tags seen from the most viewpoints
    (regions are rooms: drawn separately), the ones whose best boxes are smallest (the most
    confident localizations; no ground truth is used) and do not overlap, so the distance between
    them is a real walk."""
    objects = {i["class"] for i in instances if i.get("kind", "object") == "object"}
    seen = [t["tag"] for t in tools.list_tags()["tags"] if t["tag"] in objects and t["tag"] != "window"]
    boxes = []
    for tag in seen[:candidates]:
        proposals = tools.localize_tag(tag)["proposals"]
        if proposals:
            box = proposals[0]["box"]
            lo, hi = np.asarray(box["min"], dtype=float), np.asarray(box["max"], dtype=float)
            boxes.append((float(np.prod(hi - lo)), tag, lo, hi))
    picked: list[tuple[str, np.ndarray, np.ndarray]] = []
    for _, tag, lo, hi in sorted(boxes, key=lambda b: b[0]):
        if len(picked) == n:
            break
        if not any(np.all(lo <= top) and np.all(bottom <= hi) for _, bottom, top in picked):
            picked.append((tag, lo, hi))
    return [t for t, _, _ in picked]


def pick_room(tools) -> str | None:
    """The room tag to draw: the first of ``ROOM_PREFERENCE`` the map holds, else its most-seen
    region tag (``LocalizationOptions.region_tags``), else None."""
    regions = tools.params.region_tag_set()
    seen = [t["tag"] for t in tools.list_tags()["tags"] if t["tag"] in regions]
    for room in ROOM_PREFERENCE:
        if room in seen and tools.localize_tag(room)["proposals"]:
            return room
    return next((t for t in seen if tools.localize_tag(t)["proposals"]), None)


def walk_points(tools, a: dict, b: dict) -> tuple[np.ndarray | None, float | None]:
    """The pose-graph walk between two proposals (box centre, graph nodes, box centre) and its
    length, or (None, None) without a graph or a path."""
    graph = tools.pose_graph
    if graph is None or not graph.n_nodes:
        return None, None
    box = lambda p: np.r_[p["box"]["min"], p["box"]["max"]]  # noqa: E731
    path = graph.path(box(a), box(b))
    if not path.reachable:
        return None, None
    pts = np.vstack([np.asarray(a["center"]), graph.node_positions(path.nodes), np.asarray(b["center"])])
    return pts, float(path.length_m)


def draw(
    map_dir: Path,
    localized: dict[str, dict],
    instances: list[dict],
    rooms: list[dict],
    png: Path,
    room: str | None = None,
    walk: tuple[np.ndarray | None, float | None] = (None, None),
) -> Path:
    """Top-down picture (``tagmap.viz.plotting``, as ``tagmap topdown`` draws it): mesh sliced by
    height, rooms, camera path, the best proposal of each object tag in ``localized`` (with its
    ground-truth boxes dashed), the room tag's best proposal (the map's own), and the walk."""
    import dataclasses

    from tagmap.viz.plotting import TAG_COLOURS, Outline, TopdownOptions, save, topdown_figure
    from tagmap.viz.scene import AskResult, MapScene, Proposal

    scene = MapScene.open(map_dir)
    outlines = [Outline(r["box"], r["name"], "0.3", ":", 0.8, label_inside_top=True) for r in rooms]
    legend, boxes = {}, {}
    for tag, colour in zip(localized, TAG_COLOURS):
        outlines += [Outline(i["box"], None, colour, "--", 1.5) for i in instances if i["class"] == tag]
        top = localized[tag]["proposals"][0]
        size = " x ".join(f"{v:.1f}" for v in top["size"][:2])
        legend[tag] = f"{tag}: {top['id']} ({size} m, surface voting, peak_extent 1); dashed: ground truth"
        lo, hi = top["box"]["min"], top["box"]["max"]
        boxes[tag] = [Proposal(tag, top["id"], top["votes"], top["level"], top["n_voxels"], (*lo, *hi))]
    tags = list(localized)
    if room is not None:
        props = scene.proposals(room)[:1]
        if props:
            boxes[room], tags = props, [*tags, room]
            legend[room] = f"{room}: {props[0].proposal_id} (a room tag: one box per vote peak, at half maximum)"
    # the drawn proposals: the objects' surface-voted boxes and the room's own (the map's)
    scene = dataclasses.replace(scene, _proposals={**(scene._proposals or {}), **boxes})
    points, length = walk
    ask = None
    if points is not None:
        ask = AskResult(Path("walk"), None, None, points, length)
    vps = scene.viewpoints
    options = TopdownOptions(
        tags=tags,
        ask=ask,
        max_proposals=1,
        outlines=outlines,
        tag_legend=legend,
        title=f"tag map of the procedural apartment ({len(vps)} views, {int(vps.kept.sum())} kept)"
        + (f"; walk {' -> '.join(localized)}" if points is not None else ""),
    )
    fig, _ = topdown_figure(scene, options)
    return save(fig, png)


def write_views(map_dir: Path, out: Path, tag: str | None = None, ask_json: Path | None = None) -> tuple[Path, Path]:
    """``OUT/view.html`` (``tagmap view``) and ``OUT/topdown.png`` (``tagmap topdown``) of the map."""
    from tagmap.viz.plotting import TopdownOptions, write_topdown
    from tagmap.viz.scene import MapScene, read_ask_json
    from tagmap.viz.viewer import write_view

    scene = MapScene.open(map_dir)
    ask = read_ask_json(ask_json) if ask_json else None
    info = write_view(scene, out / "view.html", tag=tag, ask=ask)
    tags = [tag] if tag else []
    write_topdown(scene, out / "topdown.png", TopdownOptions(tags=tags, ask=ask))
    print(
        f"viewer: {out / 'view.html'} ({info['bytes'] / 1e6:.1f} MB, mesh {info['n_triangles']:,} of "
        f"{info['n_triangles_original']:,} triangles; open it in a browser, offline)"
    )
    print(f"top-down: {out / 'topdown.png'}")
    return out / "view.html", out / "topdown.png"


def box_centre_error(proposal: dict, instances: list[dict], tag: str) -> float:
    """Distance from the top proposal's centre to the nearest ground-truth box centre of the tag."""
    c = np.asarray(proposal["center"])
    centres = [np.add(i["box"][:3], i["box"][3:]) / 2 for i in instances if i["class"] == tag]
    return float(min(np.linalg.norm(c - g) for g in centres)) if centres else float("nan")


def box_distance(proposal: dict, instances: list[dict], tag: str) -> float:
    """Distance from the top proposal's centre to the nearest ground-truth box of the tag (0 when
    the centre lies inside one): a small box anywhere on a large object (a bed) counts as right."""
    c = np.asarray(proposal["center"], dtype=float)
    gaps = [
        np.linalg.norm(np.maximum(0.0, np.maximum(np.asarray(i["box"][:3]) - c, c - np.asarray(i["box"][3:]))))
        for i in instances
        if i["class"] == tag
    ]
    return float(min(gaps)) if gaps else float("nan")


def main(argv: list[str] | None = None) -> int:
    from tagmap.cli._options import add_flag

    parser = argparse.ArgumentParser(prog="python -m tagmap.demo", description=__doc__.splitlines()[0])
    add_flag(parser, "--out-dir", "--out", default="demo_out", help="output folder (scene/, map/, demo.png)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rooms", type=int, default=3)
    parser.add_argument("--frames", type=int, default=60)
    add_flag(
        parser,
        "--orbit-m",
        "--orbit",
        type=float,
        default=1.5,
        help="largest semi-axis (m) of the camera's look-around orbit in each room (the generator's default is 0.7)",
    )
    add_flag(parser, "--width-px", "--width", type=int, default=320, help="image width in pixels")
    add_flag(parser, "--height-px", "--height", type=int, default=240, help="image height in pixels")
    parser.add_argument("--luigi", action="store_true", help="build through `luigi --module pipeline` (a subprocess)")
    parser.add_argument("--workers", type=int, default=1, help="Luigi workers (with --luigi)")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    out = Path(args.out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    from tagmap.errors import TagmapError

    try:
        scene = generate(out / "scene", args.seed, args.rooms, args.frames, args.width_px, args.height_px, args.orbit_m)
    except TagmapError as exc:
        print(f"tagmap demo: {exc}", file=sys.stderr)
        return 2
    map_dir = out / "map"
    build_demo_map(scene, map_dir, args.luigi, args.workers)

    from tagmap.mapdir.artifacts import read_manifest
    from tagmap.tools import TagMapTools

    manifest = read_manifest(map_dir / "manifest.json") or {}
    scale = manifest.get("scale", {})
    print(
        f"poses: {scale.get('n_registered')}/{scale.get('n_frames')} frames registered by SfM; "
        f"scale {scale.get('scale_source')}; median camera-centre error vs the rendered poses "
        f"{100 * (scale.get('alignment_median_centre_error_m') or float('nan')):.1f} cm"
    )
    doc = json.loads((scene / "instances.json").read_text())
    instances, rooms = doc["instances"], doc.get("rooms", [])
    tools = TagMapTools.open(map_dir)
    tags = tools.list_tags()
    print(f"\ntags ({tags['n_tags']}), with the number of viewpoints that saw each:")
    print("  " + ", ".join(f"{t['tag']} ({t['n_viewpoints']})" for t in tags["tags"]))
    from tagmap.posegraph import PoseGraph

    # object boxes: surface-aware voting (OBJECT_BOX_OPTIONS), computed here from the map
    surface = TagMapTools(
        tools.tag_map, None, PoseGraph.load(map_dir), tools.params.replace(**OBJECT_BOX_OPTIONS), map_dir=map_dir
    )
    localized = {}
    for tag in pick_tags(surface, instances):
        result = surface.localize_tag(tag)
        localized[tag] = result
        top = result["proposals"][0]
        err, gap = box_centre_error(top, instances, tag), box_distance(top, instances, tag)
        print(
            f"\nlocalize_tag({tag!r}) with {OBJECT_BOX_OPTIONS}: {len(result['proposals'])} proposals; "
            f"best {top['id']} votes {top['votes']} centre {np.round(top['center'], 2).tolist()} size "
            f"{np.round(top['size'], 2).tolist()} m; {err:.2f} m from the nearest ground-truth {tag}'s centre, "
            f"{gap:.2f} m from its box{' (centre inside)' if gap == 0 else ''}"
        )
    room = pick_room(tools)
    if room is not None:
        top = tools.localize_tag(room)["proposals"][0]
        print(
            f"\nlocalize_tag({room!r}) (a room tag; the map's own proposals): best {top['id']} "
            f"size {np.round(top['size'], 2).tolist()} m"
        )
    walk: tuple = (None, None)
    if len(localized) == 2:
        a, b = (r["proposals"][0] for r in localized.values())
        d = surface.region_region_dist(a["id"], b["id"])
        print(f"\nregion_region_dist({a['id']!r}, {b['id']!r}): {json.dumps(d)}")
        walk = walk_points(surface, a, b)
    png = draw(map_dir, localized, instances, rooms, out / "demo.png", room, walk)
    print(f"\npicture: {png}\ntotal {time.perf_counter() - t0:.0f} s")
    # a request without an explicit goal object, answered offline (what `tagmap ask --no-llm` prints)
    from tagmap.cli.ask import format_goal
    from tagmap.llm import ask
    from tagmap.mapdir.atomic import json_default, write_text_atomic

    query = "please heat up my lunch"
    res = ask(map_dir, query, no_llm=True)
    print(f"\ntagmap ask {map_dir} {query!r} --no-llm\n  {res['answer']}\n  {format_goal(res)}")
    ask_json = out / "ask.json"  # the path and goal drawn by the viewer and the top-down image
    write_text_atomic(ask_json, json.dumps(res, indent=1, default=json_default) + "\n")
    write_views(map_dir, out, tag=(res.get("goal") or {}).get("tag") or next(iter(localized), None), ask_json=ask_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
