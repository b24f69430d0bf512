"""`tagmap build SCENE OUT [options]`: build a scene's map without Luigi (``tagmap.driver.build_map``).

The same stages, stage folders, hashes and published files as
``luigi --module pipeline BuildTagMap --scene-dir SCENE --out-dir OUT``, in one process: a finished
stage is reused, a map already published with these options is left as it is. Every option is
the Luigi parameter of the same name (``--tagger labels``, ``--min-depth-m 0.5``; docs/pipeline.md
lists them); an option that is on by default is switched off with ``--no-NAME`` or, as Luigi
spells it, ``--NAME false``. Progress and the stages' notes go to stderr; a bad input is one
``tagmap build: error: ...`` line and exit 2. Luigi adds parallel workers, many scenes
(``BuildTagMaps``) and a central scheduler.

examples:
  tagmap generate-scene flat --rooms 2 --frames 30 && tagmap build flat flat_map --tagger labels
  tagmap build ~/scans/kitchen kitchen_map --tagger ram_plus --tagger-device cuda
"""

from __future__ import annotations

import argparse
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_options
    from tagmap.stages.options import STAGE_OPTIONS

    p = add_command(
        subparsers,
        "build",
        usage="tagmap build SCENE OUT [options]",
        help="build a scene's map without Luigi (the same folders as BuildTagMap)",
        description=__doc__.split("\n\n", 1)[1].replace("``", "").split("\nexamples:")[0],
        epilog="examples:" + __doc__.split("examples:")[1],
    )
    p.add_argument("scene", metavar="SCENE", nargs="?", help="scene folder (or --scene-dir SCENE, as Luigi)")
    p.add_argument("out", metavar="OUT", nargs="?", help="map directory to write (or --out-dir OUT, as Luigi)")
    p.add_argument("--scene-dir", dest="scene_flag", metavar="SCENE", help=argparse.SUPPRESS)
    p.add_argument("--out-dir", dest="out_flag", metavar="OUT", help=argparse.SUPPRESS)
    seen: set[str] = set()
    for stage, options_cls in STAGE_OPTIONS.items():
        names = tuple(f.name for f in options_cls.option_fields())
        add_options(
            p,
            options_cls,
            f"{stage} stage",
            exclude=tuple(n for n in names if n in seen),
            presets=False,  # BuildTagMap has no preset parameter: the same flags as Luigi
            bool_values=True,  # --depth-filter false, as Luigi spells it, beside --no-depth-filter
        )
        seen.update(names)
    p.set_defaults(func=run)


def _folder(args: argparse.Namespace, positional: str, flag: str, name: str) -> str:
    from tagmap.errors import InputError

    given = [v for v in (getattr(args, positional), getattr(args, flag)) if v is not None]
    if len(given) != 1:
        raise InputError(
            f"give {name} once, as an operand or as --{name.lower()}-dir (tagmap build SCENE OUT)"
            if given
            else f"missing {name}: tagmap build SCENE OUT"
        )
    return str(given[0])


def run(args: argparse.Namespace) -> int:
    from tagmap.cli._options import given_options
    from tagmap.stages.options import STAGE_OPTIONS, BuildOptions

    scene, out = _folder(args, "scene", "scene_flag", "SCENE"), _folder(args, "out", "out_flag", "OUT")
    values: dict = {}
    for options_cls in STAGE_OPTIONS.values():
        values.update(given_options(options_cls, args))
    options = BuildOptions.from_flat(values)  # one InputError line for a bad value

    from tagmap.driver import build_map

    started = time.perf_counter()
    print(f"tagmap: building {scene} -> {out}", file=sys.stderr, flush=True)
    build_map(scene, out, options)
    print(f"tagmap: built {out} in {time.perf_counter() - started:.1f} s", file=sys.stderr, flush=True)
    return 0
