"""``tagmap tag``: run a tagger on image files and print each image's tags with confidences."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command, add_options
    from tagmap.stages.options import TaggingOptions

    p = add_command(
        subparsers,
        "tag",
        help="tag image files with a tagger (efficientnet-lite0, ram, ram_plus, labels, or a plug-in)",
        description=(
            "Tag image files and print each image's tags with confidences. The tagging options are the "
            "pipeline's (the same names and defaults as BuildTagMap's: tagger auto, crop ensemble on; "
            "--no-crop-ensemble tags the full image only); --option KEY=VALUE passes any other constructor "
            "keyword of the tagger. tagger auto is labels when every image has its labels/<name>.png beside "
            "images/<name>.png of a scene folder with instances.json, else efficientnet-lite0. The labels "
            "tagger reads that folder's instances.json unless --instances or --label-table is given. "
            "--tagger ram_plus (or ram) alone uses the model registered with `tagmap models download`."
        ),
        epilog=(
            "examples:\n  tagmap tag photo.jpg\n  tagmap models download ram_plus_swin_large_14m && "
            "tagmap tag --tagger ram_plus photo.jpg --json\n"
            "  tagmap tag --tagger ram --tagger-checkpoint ram_swin_large_14m.pth photo.jpg\n"
            "  tagmap tag --tagger labels --no-crop-ensemble flat/images/000000.png"
        ),
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files")
    p.add_argument(
        "--json", action="store_true", help='print [{"image": PATH, "tags": [{"tag": T, "confidence": C}, ...]}, ...]'
    )
    add_options(p, TaggingOptions, "tagging options (the pipeline's, with its defaults)")
    # the spellings of this command before its flags came from TaggingOptions, accepted, hidden
    for old, dest in (
        ("--checkpoint", "tagger_checkpoint"),
        ("--model-config", "tagger_config"),
        ("--device", "tagger_device"),
    ):
        p.add_argument(old, dest=dest, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p.add_argument("--instances", help="labels tagger: instances.json (id -> class)")
    p.add_argument("--label-table", help="labels tagger: JSON/TSV id -> tag table")
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other constructor option (VALUE parsed as JSON when it can be), repeatable",
    )
    p.set_defaults(func=run)


def _parse_option(text: str) -> tuple[str, Any]:
    from tagmap.errors import InputError

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise InputError(f"--option {text!r}: expected KEY=VALUE")
    try:
        parsed: Any = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip().replace("-", "_"), parsed


def _labels_path(image: Path) -> Path:
    """``<scene>/labels/<stem>.png`` for ``<scene>/images/<stem>.*``; else ``<stem>.labels.png`` beside it."""
    if image.parent.name == "images":
        return image.parent.parent / "labels" / f"{image.stem}.png"
    return image.with_name(f"{image.stem}.labels.png")


def tagging_options(args: argparse.Namespace):
    """The pipeline's ``TaggingOptions`` of the flags given (its defaults for the others)."""
    from tagmap.cli._options import options_from_args
    from tagmap.stages.options import TaggingOptions

    return options_from_args(TaggingOptions, args)


def tagger_name(args: argparse.Namespace, options) -> str:
    """The tagger to run: ``auto`` resolved as the pipeline resolves it for a scene folder
    (labels when every image has its labels image and an id table is known, else the default)."""
    from tagmap.taggers import DEFAULT_TAGGER

    if options.tagger != "auto":
        return options.tagger
    labelled = all(_labels_path(Path(p)).is_file() for p in args.images)
    tables = args.instances or args.label_table or _scene_instances(args.images[0]).is_file()
    return "labels" if labelled and tables else DEFAULT_TAGGER


def _scene_instances(image: str) -> Path:
    return Path(image).resolve().parent.parent / "instances.json"


def tagger_options(args: argparse.Namespace, options=None, name: str | None = None) -> dict[str, Any]:
    """Constructor keywords of the tagger from the command line: those the pipeline's options
    give (``TaggingOptions.tagger_kwargs``), the labels tagger's tables and ``--option``s."""
    from tagmap.errors import InputError

    options = options if options is not None else tagging_options(args)
    name = name or tagger_name(args, options)
    kwargs = options.tagger_kwargs(name)
    for flag in ("instances", "label_table"):
        if getattr(args, flag) is not None:
            kwargs[flag] = getattr(args, flag)
    for text in args.option:
        key, value = _parse_option(text)
        kwargs[key] = value
    if name == "labels" and "instances" not in kwargs and "label_table" not in kwargs:
        instances = _scene_instances(args.images[0])
        if not instances.is_file():
            raise InputError(f"{args.images[0]}: the labels tagger needs --instances or --label-table (no {instances})")
        kwargs["instances"] = str(instances)
    return kwargs


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tagmap.filters import CropEnsemble
    from tagmap.imaging import load_labels, load_rgb
    from tagmap.taggers import TaggerInput, create_tagger

    options = tagging_options(args)
    name = tagger_name(args, options)
    tagger = create_tagger(name, **tagger_options(args, options, name))
    crops = tuple(float(c) for c in options.crop_fractions)
    if options.crop_ensemble and crops:  # as the pipeline's tagging stage
        tagger = CropEnsemble(tagger, crop_fractions=crops)
    batch = max(int(getattr(tagger, "batch_size", None) or 8), 1)
    results: list[dict[str, Any]] = []
    with tqdm(
        total=len(args.images),
        desc=f"tagging ({tagger.tagger_id})",
        unit="img",
        file=sys.stderr,
        disable=len(args.images) < 2 or not sys.stderr.isatty(),
    ) as bar:
        for start in range(0, len(args.images), batch):
            paths = args.images[start : start + batch]
            inputs = []
            for path in paths:
                labels = load_labels(_labels_path(Path(path))) if name == "labels" else None
                inputs.append(TaggerInput(image=load_rgb(path), labels=labels, path=str(path)))
            for path, tags in zip(paths, tagger.tag_batch(inputs)):
                results.append(
                    {"image": str(path), "tags": [{"tag": t, "confidence": round(float(c), 6)} for t, c in tags]}
                )
            bar.update(len(paths))
    if args.json:
        json.dump(results, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        from tagmap.names import printable

        for rec in results:
            shown = ", ".join(f"{printable(t['tag'], quote=False)} {t['confidence']:.3f}" for t in rec["tags"])
            print(f"{printable(rec['image'], quote=False)}: {shown or '(no tags)'}")
    return 0
