"""`tagmap memory SCENE_DIR... --out-dir DIR`: tag-map memory against embedding maps (paper fig. 5).

For each scene folder (procedural apartment or `tagmap simulate-views` output) a tag map is built
with the labels tagger (or reused from DIR/maps), and its bytes on disk and in memory are
compared with an OpenScene-style (768 float16 per point) and an OpenMask3D-style (768 float16 +
one bit per point, per instance) map of the same scene. `--procedural 1-10` first generates
seeded apartments of 1 to 10 rooms into DIR/scenes. Writes memory.json, memory.md, memory.png.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _room_range(text: str) -> list[int]:
    from tagmap.errors import InputError

    try:
        if "-" in text:
            a, b = (int(v) for v in text.split("-", 1))
            return list(range(a, b + 1))
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--procedural {text!r}: give a range like 1-10 or a list like 1,4,10") from None


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_flag

    p = add_command(
        subparsers,
        "memory",
        help="tag map bytes vs OpenScene/OpenMask3D-style maps over scene sizes",
        description=__doc__.splitlines()[0],
        epilog="example:\n  tagmap memory --procedural 2,4,8 --out-dir memory/",
    )
    p.add_argument("scenes", nargs="*", metavar="SCENE_DIR", help="scene folders (docs/scene-format.md)")
    p.add_argument(
        "--procedural",
        metavar="ROOMS",
        default=None,
        help="also generate apartments with these room counts (e.g. 1-10)",
    )
    p.add_argument(
        "--frames-per-room", type=int, default=15, help="frames per room of generated apartments (default 15)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of generated apartments (default 0)")
    p.add_argument(
        "--density-from",
        metavar="PREFIX",
        default=None,
        help="mmdet3d scan whose vertex density sizes procedural point clouds "
        "(default: a simulated scan among SCENE_DIR)",
    )
    add_flag(p, "--out-dir", "--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.evaluation.memory import compare_scenes, memory_markdown

    scenes = [Path(s) for s in args.scenes]
    out = Path(args.out_dir)
    if args.procedural:
        from tagmap.scenes.procedural import generate_scene

        for n in _room_range(args.procedural):
            d = out / "scenes" / f"apartment_{n:02d}_rooms"
            if not (d / "cameras.json").is_file():
                generate_scene(d, seed=args.seed, n_rooms=n, n_frames=args.frames_per_room * n, width=160, height=120)
            scenes.append(d)
    if not scenes:
        raise InputError("give scene folders or --procedural ROOMS")
    rows = compare_scenes(scenes, out, density_prefix=args.density_from)
    print(memory_markdown(rows))
    print(f"wrote {out / 'memory.json'}, {out / 'memory.md'}, {out / 'memory.png'}", file=sys.stderr)
    return 0
