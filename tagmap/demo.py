"""`make demo`: the whole pipeline on the project's procedural apartment, and a picture of it.

    python -m tagmap.demo [--out demo_out] [--seed 0] [--rooms 3] [--frames 36]

1. generates a small apartment (named rooms, furniture with class names and boxes, textured
   walls) and renders a walk-through into a label-carrying scene folder (RGB, depth, instance
   ids, poses) under ``OUT/scene`` (kept when it already matches the arguments);
2. runs ``BuildTagMap`` on it with ``--poses sfm-aligned``: SfM on the images with the scale
   fitted to depth (every stage really runs), then a similarity fit onto the rendered poses so
   the map is in the scene's frame, and the ``labels`` tagger (instance ids -> class names);
3. prints the tags, localizes two of them through the tool API (``tagmap.tools``);
4. writes ``OUT/demo.png``: top-down view of the mesh, the rooms, the camera path (kept and
   dropped views), the proposal boxes of the two tags and their ground-truth boxes.

Takes one to a few minutes on 2 cores. The map itself is ``OUT/map`` (a normal map directory:
``tagmap tags OUT/map``, ``tagmap localize OUT/map fridge``).
"""

from __future__ import annotations

import argparse
import json
import os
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


def generate(scene_dir: Path, seed: int, rooms: int, frames: int, width: int, height: int) -> Path:
    """The procedural scene folder (re-generated only when the arguments changed)."""
    from tagmap.scenes.procedural import generate_scene

    want = {"seed": seed, "rooms": rooms, "frames": frames, "width": width, "height": height}
    if _scene_matches(scene_dir, want):
        print(f"scene: {scene_dir} (already generated)")
        return scene_dir
    t0 = time.perf_counter()
    generate_scene(scene_dir, seed=seed, n_rooms=rooms, n_frames=frames, width=width, height=height)
    (scene_dir / ".demo-args.json").write_text(json.dumps(want))
    print(f"scene: {scene_dir} ({frames} frames {width}x{height}, {rooms} rooms) in {time.perf_counter() - t0:.0f} s")
    return scene_dir


def build_map(scene_dir: Path, map_dir: Path, workers: int = 1) -> None:
    """Run BuildTagMap (SfM aligned to the rendered poses, labels tagger) with a local scheduler."""
    import luigi

    import pipeline

    task = pipeline.BuildTagMap(scene_dir=str(scene_dir), out_dir=str(map_dir), poses="sfm-aligned",
                                tagger="labels", tagger_threads=1)
    t0 = time.perf_counter()
    result = luigi.build([task], local_scheduler=True, detailed_summary=True, workers=workers, log_level="WARNING")
    if result.status not in (luigi.execution_summary.LuigiStatusCode.SUCCESS,
                             luigi.execution_summary.LuigiStatusCode.SUCCESS_WITH_RETRY):
        status = json.loads((map_dir / "build-status.json").read_text()) if (map_dir / "build-status.json").exists() else {}
        raise SystemExit(f"demo: BuildTagMap failed: {status.get('message') or result.summary_text}")
    print(f"map: {map_dir} in {time.perf_counter() - t0:.0f} s")


def pick_tags(tools, instances: list[dict], n: int = 2) -> list[str]:
    """Object tags seen from the most viewpoints (regions are rooms: less telling) whose best
    proposal boxes do not overlap, so the distance between them is a real walk."""
    objects = {i["class"] for i in instances if i.get("kind") == "object"}
    counts = [t["tag"] for t in tools.list_tags()["tags"] if t["tag"] in objects and t["tag"] != "window"]
    picked: list[tuple[str, np.ndarray, np.ndarray]] = []
    for tag in counts:
        if len(picked) == n:
            break
        proposals = tools.localize_tag(tag)["proposals"]
        if not proposals:
            continue
        box = proposals[0]["box"]
        lo, hi = np.asarray(box["min"], dtype=float), np.asarray(box["max"], dtype=float)
        if not any(np.all(lo <= h) and np.all(l <= hi) for _, l, h in picked):
            picked.append((tag, lo, hi))
    return [t for t, _, _ in picked]


def draw(map_dir: Path, scene_dir: Path, localized: dict[str, dict], instances: list[dict], rooms: list[dict],
         png: Path) -> Path:
    """Top-down picture: mesh points, rooms, camera path, proposals vs ground-truth boxes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from tagmap.artifacts import read_viewpoints
    from tagmap.mesh import read_mesh

    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    mesh = read_mesh(map_dir / "mesh.ply")
    v = np.asarray(mesh.vertices)
    wall = v[(v[:, 2] > 0.3) & (v[:, 2] < 2.0)]
    if len(wall) > 40000:
        wall = wall[np.random.default_rng(0).choice(len(wall), 40000, replace=False)]
    ax.scatter(wall[:, 0], wall[:, 1], s=0.2, c="0.65", label="mesh (0.3-2 m)", rasterized=True)
    for room in rooms:
        x0, y0, _, x1, y1, _ = room["box"]
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.3", lw=0.8, ls=":"))
        ax.text((x0 + x1) / 2, y1 - 0.25, room["name"], ha="center", va="top", fontsize=9, color="0.3")
    vps = read_viewpoints(map_dir / "viewpoints.parquet")
    c = vps.camera_centers
    ax.plot(c[:, 0], c[:, 1], "-", c="tab:blue", lw=0.8, alpha=0.6)
    ax.scatter(c[vps.kept, 0], c[vps.kept, 1], s=12, c="tab:blue", label="camera (kept)", zorder=3)
    if (~vps.kept).any():
        ax.scatter(c[~vps.kept, 0], c[~vps.kept, 1], s=20, marker="x", c="tab:red", label="camera (depth filter)", zorder=3)
    colors = ["tab:orange", "tab:green", "tab:purple", "tab:brown"]
    for (tag, result), color in zip(localized.items(), colors):
        for inst in (i for i in instances if i["class"] == tag):
            x0, y0, _, x1, y1, _ = inst["box"]
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=color, lw=1.5, ls="--"))
        for k, p in enumerate(result["proposals"][:1]):
            (x0, y0, _), (x1, y1, _) = p["box"]["min"], p["box"]["max"]
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=True, fc=color, alpha=0.25, ec=color, lw=2,
                                   label=f"{tag}: proposal {p['id']} (votes {p['votes']}); dashed = ground truth"))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"tag map of the procedural apartment ({len(vps)} views, {int(vps.kept.sum())} kept)")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    fig.tight_layout()
    from tagmap.atomic import save_figure_atomic

    save_figure_atomic(fig, png)
    plt.close(fig)
    return png


def box_centre_error(proposal: dict, instances: list[dict], tag: str) -> float:
    """Distance from the top proposal's centre to the nearest ground-truth box centre of the tag."""
    c = np.asarray(proposal["center"])
    centres = [np.add(i["box"][:3], i["box"][3:]) / 2 for i in instances if i["class"] == tag]
    return float(min(np.linalg.norm(c - g) for g in centres)) if centres else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tagmap.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="demo_out", help="output folder (scene/, map/, demo.png)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rooms", type=int, default=3)
    parser.add_argument("--frames", type=int, default=36)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = generate(out / "scene", args.seed, args.rooms, args.frames, args.width, args.height)
    map_dir = out / "map"
    build_map(scene, map_dir, args.workers)

    from tagmap.artifacts import read_manifest
    from tagmap.tools import TagMapTools

    manifest = read_manifest(map_dir / "manifest.json") or {}
    scale = manifest.get("scale", {})
    print(f"poses: {scale.get('n_registered')}/{scale.get('n_frames')} frames registered by SfM; "
          f"scale {scale.get('scale_source')}; median camera-centre error vs the rendered poses "
          f"{100 * (scale.get('alignment_median_centre_error_m') or float('nan')):.1f} cm")
    doc = json.loads((scene / "instances.json").read_text())
    instances, rooms = doc["instances"], doc.get("rooms", [])
    tools = TagMapTools.open(map_dir)
    tags = tools.list_tags()
    print(f"\ntags ({tags['n_tags']}), with the number of viewpoints that saw each:")
    print("  " + ", ".join(f"{t['tag']} ({t['n_viewpoints']})" for t in tags["tags"]))
    localized = {}
    for tag in pick_tags(tools, instances):
        result = tools.localize_tag(tag)
        localized[tag] = result
        top = result["proposals"][0]
        err = box_centre_error(top, instances, tag)
        print(f"\nlocalize_tag({tag!r}): {len(result['proposals'])} proposals; best {top['id']} votes {top['votes']} "
              f"centre {np.round(top['center'], 2).tolist()} size {np.round(top['size'], 2).tolist()} m; "
              f"{err:.2f} m from the nearest ground-truth {tag}")
    if len(localized) == 2:
        a, b = (r["proposals"][0]["id"] for r in localized.values())
        d = tools.region_region_dist(a, b)
        print(f"\nregion_region_dist({a!r}, {b!r}): {json.dumps(d)}")
    png = draw(map_dir, scene, localized, instances, rooms, out / "demo.png")
    print(f"\npicture: {png}\ntotal {time.perf_counter() - t0:.0f} s")
    # a request without an explicit goal object, answered offline (what `tagmap ask --no-llm` prints)
    from tagmap.cli.ask import format_goal
    from tagmap.llm import ask

    query = "please heat up my lunch"
    res = ask(map_dir, query, no_llm=True)
    print(f"\ntagmap ask {map_dir} {query!r} --no-llm\n  {res['answer']}\n  {format_goal(res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
