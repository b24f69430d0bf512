"""A seeded synthetic tag map for measuring grounding (``eval-queries``, ``make bench``, tests).

Nine 5 m x 5 m rooms in a 3 x 3 grid; in them the 25 entities of the paper's test queries
(``data/paper_queries.tsv``), the furniture and rooms of the procedural apartment
(``tagmap.scenes.procedural``), and generic tags (floor, wall, white, ...) as a tagger emits them.
Each object gets a box and six viewpoints that look at it from 1.2-2.4 m; every viewpoint carries
the tags of all objects whose centre lies in its frustum (60 x 45 degree field of view, 0.2-3.5 m),
the room it stands in, and generic tags at their usual rates. Proposals are localized with the
default parameters and a pose graph joins viewpoints within 2 m (no mesh: walls are not modelled),
so every tool, goal and path works on it. ``truth.json`` holds each object's box.

``n_tags`` pads the vocabulary with further household tags (from ``data/llm_tag_uses.tsv``) up to
that many (the 100-tag map of the latency benchmark).

``vocabulary`` builds the map of one evaluation vocabulary instead (``data/vocab_<name>.tsv``:
``apartment``, the generated 7-room apartment's 34 label tags, or ``household_ram``, 136
RAM-spelled tags of a home scan; or a path to such a file): its rooms laid out on a grid, its
objects and false tags placed in them as above, its generic tags at a tagger's rates.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from tagmap.grounding.baseline import DATA_DIR, read_uses

ROOMS = ("living room", "kitchen", "bedroom", "bathroom", "office", "dining room", "hallway", "terrace", "stairwell")
ROOM_SIZE_M = 5.0
GENERIC_RATES = {
    "floor": 0.85,
    "wall": 0.9,
    "indoor": 0.8,
    "white": 0.6,
    "room": 0.55,
    "ceiling": 0.4,
    "home": 0.5,
    "wood": 0.35,
    "light": 0.45,
    "interior design": 0.3,
    "furniture": 0.35,
    "sit": 0.1,
    "sleep": 0.06,
    "person": 0.05,
    "black": 0.3,
    "apartment": 0.2,
}
VIEWS_PER_OBJECT = 6
FX = 320.0 / (2 * math.tan(math.radians(30)))  # 60 degree horizontal field of view at 320 px


VOCABULARY_KINDS = ("object", "room", "generic", "false")
DEFAULT_GENERIC_RATE = 0.4


def vocabulary_file(name: str | os.PathLike) -> Path:
    """The file of a named evaluation vocabulary (``apartment``, ``household_ram``) or a path."""
    from tagmap.errors import InputError

    p = Path(name)
    if p.is_file():
        return p
    named = DATA_DIR / f"vocab_{name}.tsv"
    if named.is_file():
        return named
    known = sorted(f.stem[len("vocab_") :] for f in DATA_DIR.glob("vocab_*.tsv"))
    raise InputError(f"vocabulary {str(name)!r}: no such file; give a tag<TAB>kind file or one of {', '.join(known)}")


def read_vocabulary(name: str | os.PathLike) -> list[tuple[str, str]]:
    """``[(tag, kind)]`` of a vocabulary file (lines ``tag<TAB>kind``, kind one of
    ``VOCABULARY_KINDS``; ``#`` comments and a ``tag<TAB>kind`` header are skipped)."""
    from tagmap.errors import InputError

    p = vocabulary_file(name)
    out = []
    for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.startswith("#") or line.split("\t")[:2] == ["tag", "kind"]:
            continue
        cols = line.split("\t")
        if len(cols) < 2 or cols[1].strip() not in VOCABULARY_KINDS or not cols[0].strip():
            raise InputError(f"{p}:{n}: expected tag<TAB>kind with kind one of {', '.join(VOCABULARY_KINDS)}")
        out.append((cols[0].strip(), cols[1].strip()))
    return out


def paper_entities(queries_file: str | os.PathLike | None = None) -> list[str]:
    from tagmap.llm.queries import PAPER_QUERIES, read_queries

    out: list[str] = []
    for q in read_queries(queries_file or PAPER_QUERIES):
        for t in q["acceptable"]:
            if t not in out:
                out.append(t)
    return out


def apartment_objects() -> list[str]:
    from tagmap.scenes.procedural import ROOM_FURNITURE

    out: list[str] = []

    def walk(spec):
        yield spec.class_name
        for s in spec.on_top:
            yield from walk(s)

    for specs in ROOM_FURNITURE.values():
        for spec in specs:
            for c in walk(spec):
                if c not in out:
                    out.append(c)
    for extra in ("chair", "window"):
        if extra not in out:
            out.append(extra)
    return out


def build_query_map(
    out_dir: str | os.PathLike,
    seed: int = 0,
    n_tags: int | None = None,
    extra_objects: list[str] | tuple[str, ...] = (),
    vocabulary: str | os.PathLike | None = None,
) -> Path:
    """Write the synthetic map to ``out_dir`` (a normal map directory) and return its path."""
    from tagmap.localization import localize_all
    from tagmap.mapdir import artifacts
    from tagmap.posegraph import build_pose_graph
    from tagmap.tag_map import TagMap
    from tagmap.viewpoints import ViewpointTable, look_at

    rng = np.random.default_rng(seed)
    room_names: tuple[str, ...] = ROOMS
    generic_rates = GENERIC_RATES
    if vocabulary is not None:
        vocab = read_vocabulary(vocabulary)
        room_names = tuple(dict.fromkeys(t for t, k in vocab if k == "room")) or ("room",)
        generic_rates = {t: GENERIC_RATES.get(t, DEFAULT_GENERIC_RATE) for t, k in vocab if k == "generic"}
    cols = math.ceil(math.sqrt(len(room_names)))
    rooms = {
        name: (
            np.array([(i % cols) * ROOM_SIZE_M, (i // cols) * ROOM_SIZE_M, 0.0]),
            np.array([(i % cols + 1) * ROOM_SIZE_M, (i // cols + 1) * ROOM_SIZE_M, 2.6]),
        )
        for i, name in enumerate(room_names)
    }
    if vocabulary is not None:
        objects = [t for t, k in dict.fromkeys(vocab) if k in ("object", "false") and t not in rooms]
        objects += [t for t in extra_objects if t not in objects and t not in rooms]
    else:
        objects = [
            t for t in dict.fromkeys(paper_entities() + apartment_objects() + list(extra_objects)) if t not in rooms
        ]
    if n_tags is not None:
        pool = [
            t
            for t in read_uses(DATA_DIR / "llm_tag_uses.tsv")
            if t not in objects and t not in rooms and t not in generic_rates
        ]
        while len(objects) + len(rooms) + len(generic_rates) < n_tags and pool:
            objects.append(pool.pop(0))
    boxes: dict[str, list[float]] = {}
    for t in objects:
        room = room_names[int(rng.integers(len(room_names)))]
        lo, hi = rooms[room]
        size = rng.uniform([0.3, 0.3, 0.3], [1.2, 1.0, 1.2])
        c = rng.uniform(lo[:2] + 0.8, hi[:2] - 0.8)
        z0 = float(rng.choice([0.0, 0.0, 0.8, 1.2]))
        boxes[t] = [
            float(c[0] - size[0] / 2),
            float(c[1] - size[1] / 2),
            z0,
            float(c[0] + size[0] / 2),
            float(c[1] + size[1] / 2),
            z0 + float(size[2]),
        ]
    poses: list[np.ndarray] = []
    vids: list[str] = []
    for t in objects:
        b = np.asarray(boxes[t])
        centre = (b[:3] + b[3:]) / 2
        lo, hi = next(v for v in rooms.values() if np.all(centre[:2] >= v[0][:2]) and np.all(centre[:2] <= v[1][:2]))
        for _ in range(VIEWS_PER_OBJECT):
            for _try in range(50):
                a = rng.uniform(0, 2 * math.pi)
                r = rng.uniform(1.2, 2.4)
                cam = np.array([centre[0] + r * math.cos(a), centre[1] + r * math.sin(a), 1.3])
                if np.all(cam[:2] > lo[:2] + 0.2) and np.all(cam[:2] < hi[:2] - 0.2):
                    break
            fwd = centre - cam
            fwd[2] = min(fwd[2], -0.05)
            poses.append(look_at(cam, fwd))
            vids.append(f"v{len(vids):04d}")
    n = len(poses)
    T = np.stack(poses)
    vt = ViewpointTable(
        viewpoint_id=np.array(vids, dtype=object),
        image_path=np.array([f"synthetic/{v}.png" for v in vids], dtype=object),
        T_world_cam=T,
        fx=np.full(n, FX),
        fy=np.full(n, FX),
        cx=np.full(n, 160.0),
        cy=np.full(n, 120.0),
        width=np.full(n, 320),
        height=np.full(n, 240),
        near_m=np.full(n, 0.2),
        far_m=np.full(n, 3.5),
        depth_mean_m=np.full(n, 2.0),
        depth_median_m=np.full(n, 2.0),
        depth_p80_m=np.full(n, 2.8),
        kept=np.ones(n, bool),
        filter_reason=np.array([None] * n, dtype=object),
    )
    tag_views: dict[str, dict[str, float]] = {}
    R = T[:, :3, :3]
    C = T[:, :3, 3]
    for t in objects:
        b = np.asarray(boxes[t])
        p = (b[:3] + b[3:]) / 2
        cam = np.einsum("nji,nj->ni", R, p[None] - C)  # world -> camera: R^T (p - c)
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = FX * cam[:, 0] / z + 160.0
            v = FX * cam[:, 1] / z + 120.0
        seen = (z > 0.2) & (z < 3.5) & (u >= 0) & (u < 320) & (v >= 0) & (v < 240)
        tag_views[t] = {vids[i]: float(rng.uniform(0.6, 1.0)) for i in np.flatnonzero(seen)}
    for room, (lo, hi) in rooms.items():
        inside = np.all((C[:, :2] >= lo[:2]) & (C[:, :2] <= hi[:2]), axis=1)
        tag_views[room] = {vids[i]: float(rng.uniform(0.6, 1.0)) for i in np.flatnonzero(inside)}
        boxes[room] = [*map(float, lo), *map(float, hi)]
    for g, rate in generic_rates.items():
        tag_views[g] = {vids[i]: float(rng.uniform(0.6, 1.0)) for i in np.flatnonzero(rng.random(n) < rate)}
    tag_views = {t: v for t, v in tag_views.items() if v}
    tm = TagMap.from_dict(vt, tag_views)
    d = Path(out_dir)
    manifest = artifacts.build_manifest(
        scene={
            "synthetic": "tagmap.llm.synthetic.build_query_map",
            "seed": int(seed),
            "n_tags": len(tm),
            "n_viewpoints": n,
            **({"vocabulary": str(vocabulary)} if vocabulary is not None else {}),
        }
    )
    artifacts.save_map(d, tm, manifest)
    artifacts.write_proposals(d / artifacts.PROPOSALS_FILE, localize_all(tm))
    nodes, edges, _info = build_pose_graph(vt, mesh=None, radius_m=2.0)
    artifacts.write_pose_graph(d, nodes, edges)
    from tagmap.mapdir.atomic import write_text_atomic

    write_text_atomic(d / "truth.json", json.dumps({"seed": int(seed), "boxes": boxes}, indent=1) + "\n")
    return d
