"""`tagmap ablate SCENE_DIR... --out-dir DIR`: ablations of map construction (paper table 3, fig. 6).

On procedural scenes with the labels tagger: crop ensemble on/off, depth filter on/off, label
noise rates, and top-K viewpoints by confidence (K = 1, 5, 10, 20, all); object and region
tables pooled over the scenes. `--procedural N` first generates N seeded apartments into
DIR/scenes. Writes ablations.json and ablations.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_flag

    p = add_command(
        subparsers,
        "ablate",
        help="ablations: crop ensemble, depth filter, label noise, top-K views",
        description=__doc__.splitlines()[0],
        epilog="example:\n  tagmap ablate --procedural 3 --rooms 3 --frames 40 --out-dir ablations/",
    )
    p.add_argument("scenes", nargs="*", metavar="SCENE_DIR", help="procedural scene folders (docs/scene-format.md)")
    p.add_argument("--procedural", type=int, default=0, metavar="N", help="also generate N seeded apartments")
    p.add_argument("--rooms", type=int, default=4, help="rooms per generated apartment (default 4)")
    p.add_argument("--frames", type=int, default=60, help="frames per generated apartment (default 60)")
    p.add_argument("--seed", type=int, default=0, help="first seed of generated apartments (default 0)")
    p.add_argument(
        "--top-k", default="1,5,10,20", help="comma-separated K values (default 1,5,10,20; 'all' is always run)"
    )
    p.add_argument(
        "--noise",
        default="0.01:0,0.05:0,0:0.2,0.02:0.2",
        help="comma-separated fp:fn label-noise rates (default 0.01:0,0.05:0,0:0.2,0.02:0.2)",
    )
    add_flag(p, "--out-dir", "--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagmap.errors import InputError
    from tagmap.evaluation.ablations import ablations_markdown, default_variants, run_ablations

    out = Path(args.out_dir)
    scenes = [Path(s) for s in args.scenes]
    if args.procedural:
        from tagmap.scenes.procedural import generate_scene

        for i in range(args.procedural):
            d = out / "scenes" / f"apartment_seed{args.seed + i}"
            if not (d / "cameras.json").is_file():
                generate_scene(d, seed=args.seed + i, n_rooms=args.rooms, n_frames=args.frames, width=160, height=120)
            scenes.append(d)
    if not scenes:
        raise InputError("give scene folders or --procedural N")
    try:
        ks = [int(k) for k in args.top_k.split(",") if k.strip()]
        pairs = [[float(x) for x in pair.split(":")] for pair in args.noise.split(",") if pair.strip()]
    except ValueError:
        raise InputError("--top-k takes integers like 1,5,10; --noise takes fp:fn pairs like 0.01:0,0:0.2") from None
    if any(k < 1 for k in ks) or any(len(p) != 2 or not all(0 <= x <= 1 for x in p) for p in pairs):
        raise InputError("--top-k values must be >= 1 and --noise rates in [0, 1] as fp:fn pairs")
    noise = [(p[0], p[1]) for p in pairs]
    results = run_ablations(scenes, default_variants(noise, ks), out)
    print(ablations_markdown(results))
    print(f"wrote {out / 'ablations.json'}, {out / 'ablations.md'}", file=sys.stderr)
    return 0
