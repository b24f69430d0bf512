"""`tagmap convert-ram-checkpoint --trust-checkpoint IN.pth OUT.pth`: one-time weights-only conversion.

The RAM taggers read checkpoints only with ``torch.load(weights_only=True)``. A file that holds
other pickled objects (upstream's training scripts may save a config object beside the weights)
cannot be read that way. This command unpickles such a file once, with full pickle, which can run
code stored in the file, so it demands ``--trust-checkpoint``; it then writes only the model's
tensors as ``{"model": state_dict}`` to OUT, atomically, and checks that OUT loads weights-only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COMMAND = "convert-ram-checkpoint"


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command

    parser = add_command(
        subparsers,
        COMMAND,
        help="convert a RAM / RAM++ checkpoint that needs full unpickling into a weights-only file",
        description=(
            "Unpickle a RAM / RAM++ checkpoint once (explicit --trust-checkpoint) and write its tensors as "
            "a weights-only file, atomically."
        ),
        epilog=f"example:\n  tagmap {COMMAND} --trust-checkpoint ram_swin_large_14m.pth ram_weights_only.pth",
    )
    parser.add_argument("source", metavar="IN.pth", help="checkpoint to convert (e.g. ram_swin_large_14m.pth)")
    parser.add_argument("target", metavar="OUT.pth", help="weights-only file to write")
    parser.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="required: unpickle IN with full pickle (can run code from the file); only for files you trust",
    )
    parser.add_argument(
        "--drop-captioning",
        action="store_true",
        help="leave out RAM's captioning parts (tag_encoder.*, text_decoder.*), which tagging never uses",
    )
    parser.set_defaults(func=run)


def convert(source: str | Path, target: str | Path, trust_checkpoint: bool, drop_captioning: bool = False) -> int:
    """Convert ``source`` into a weights-only ``target``; returns the number of tensors written."""
    from tagmap.errors import InputError, TagmapError
    from tagmap.taggers.ram.checkpoint import convert_to_weights_only

    source, target = Path(source), Path(target)
    if not source.is_file():
        raise InputError(f"{source}: checkpoint not found; pass the downloaded .pth file as IN")
    if not trust_checkpoint:
        raise TagmapError(
            f"{source}: converting unpickles the file with full pickle, which can run code stored in it; "
            f"if it comes from a source you trust, run again with --trust-checkpoint: "
            f"tagmap {COMMAND} --trust-checkpoint {source} {target}"
        )
    if target.resolve() == source.resolve():
        raise InputError(f"{target}: OUT must differ from IN; write the weights-only file under a new name")
    count, _ = convert_to_weights_only(source, target, drop_captioning=drop_captioning)
    return count


def run(args: argparse.Namespace) -> int:
    count = convert(args.source, args.target, args.trust_checkpoint, args.drop_captioning)
    print(f"wrote {args.target}: {count} tensors, loads with torch.load(weights_only=True)", file=sys.stderr)
    return 0
