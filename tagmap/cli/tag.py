"""``tagmap tag``: run a tagger on image files and print each image's tags with confidences."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.taggers import DEFAULT_TAGGER

    p = subparsers.add_parser(
        "tag",
        help="tag image files with a tagger (efficientnet-lite0, ram, ram_plus, labels, or a plug-in)",
        description=(
            "Tag image files and print each image's tags with confidences. Options map to the "
            "tagger's constructor keywords; --option KEY=VALUE passes any other one. "
            "The labels tagger reads labels/<name>.png beside images/<name>.png of a scene folder "
            "and that folder's instances.json unless --instances or --label-table is given. "
            "--tagger ram_plus (or ram) alone uses the model registered with `tagmap models download`."
        ),
        epilog=(
            "examples:\n  tagmap tag photo.jpg\n  tagmap models download ram_plus_swin_large_14m && "
            "tagmap tag --tagger ram_plus photo.jpg --json\n"
            "  tagmap tag --tagger ram --tagger-checkpoint ram_swin_large_14m.pth photo.jpg"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files")
    p.add_argument(
        "--tagger", default=DEFAULT_TAGGER, help=f"tagger name (default {DEFAULT_TAGGER}; see docs/taggers.md)"
    )
    p.add_argument(
        "--json", action="store_true", help='print [{"image": PATH, "tags": [{"tag": T, "confidence": C}, ...]}, ...]'
    )
    p.add_argument(
        "--tagger-model",
        metavar="NAME",
        help="ram/ram_plus: a model registered with `tagmap models` (default ram_plus_swin_large_14m / "
        "ram_swin_large_14m); --tagger-checkpoint wins",
    )
    # flags named like the pipeline's parameters; the older spellings stay accepted, hidden
    p.add_argument(
        "--tagger-checkpoint", dest="checkpoint", help="model checkpoint (.pth), e.g. ram_swin_large_14m.pth"
    )
    p.add_argument("--checkpoint", dest="checkpoint", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p.add_argument("--tagger-config", dest="model_config", help="model config JSON (e.g. a tiny RAM config)")
    p.add_argument("--model-config", dest="model_config", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p.add_argument("--tag-list", help="tag list TXT, one tag per line")
    p.add_argument("--thresholds", help="per-tag thresholds TXT, one per line")
    p.add_argument(
        "--crop-ensemble",
        action="store_true",
        help="keep only tags the full image and its 5%% and 10%% centre crops agree on",
    )
    p.add_argument("--tagger-device", dest="device", help="torch device (cpu, cuda, ...)")
    p.add_argument("--device", dest="device", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p.add_argument("--batch-size", type=int, help="images per forward pass")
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


def tagger_options(args: argparse.Namespace) -> dict[str, Any]:
    """Constructor keywords from the command line (only the options actually given; the
    keywords the pipeline's options map to are ``TaggingOptions.CONSTRUCTOR_KEYWORDS``)."""
    from tagmap.errors import InputError
    from tagmap.stages.options import TaggingOptions

    keywords = TaggingOptions.CONSTRUCTOR_KEYWORDS
    options: dict[str, Any] = {}
    for flag, key in (
        ("tagger_model", keywords["tagger_model"]),
        ("checkpoint", keywords["tagger_checkpoint"]),
        ("model_config", keywords["tagger_config"]),
        ("tag_list", keywords["tag_list"]),
        ("thresholds", keywords["thresholds"]),
        ("device", keywords["tagger_device"]),
        ("batch_size", keywords["batch_size"]),
        ("instances", "instances"),
        ("label_table", "label_table"),
    ):
        value = getattr(args, flag)
        if value is not None:
            options[key] = value
    for text in args.option:
        key, value = _parse_option(text)
        options[key] = value
    if args.tagger == "labels" and "instances" not in options and "label_table" not in options:
        scene = Path(args.images[0]).resolve().parent.parent
        if not (scene / "instances.json").is_file():
            raise InputError(
                f"{args.images[0]}: the labels tagger needs --instances or --label-table (no "
                f"{scene / 'instances.json'})"
            )
        options["instances"] = str(scene / "instances.json")
    return options


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tagmap.filters import CropEnsemble
    from tagmap.imaging import load_labels, load_rgb
    from tagmap.taggers import TaggerInput, create_tagger

    tagger = create_tagger(args.tagger, **tagger_options(args))
    if args.crop_ensemble:
        tagger = CropEnsemble(tagger)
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
                labels = load_labels(_labels_path(Path(path))) if args.tagger == "labels" else None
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
