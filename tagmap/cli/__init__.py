"""The `tagmap` console script.

Each subcommand lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (called with the parsed
namespace, returning an exit code). Modules are discovered, so adding a subcommand touches no
shared file. Everything a command prints goes through ``tagmap.terminal.escaped_output`` (no
control character from a map or a server reaches the terminal), and an error is one line.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys


def build_parser() -> argparse.ArgumentParser:
    from tagmap import __version__

    parser = argparse.ArgumentParser(prog="tagmap", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"tagmap {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors on stderr")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    from tagmap.terminal import escaped_output

    with escaped_output():
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    from tagmap.errors import TagmapError
    from tagmap.names import printable

    parser = build_parser()
    args = parser.parse_args(argv)
    # tagmap's own notes (e.g. checkpoint parts ignored) go to stderr, one line each
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("tagmap: %(message)s"))
    log = logging.getLogger("tagmap")
    log.addHandler(handler)
    log.setLevel(logging.WARNING if args.quiet else logging.INFO)
    try:
        return int(args.func(args) or 0)
    except TagmapError as exc:
        print(f"tagmap {args.command}: error: {printable(str(exc), quote=False)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `tagmap tags OUT | head`
        sys.stderr.close()
        return 0
    finally:  # one handler per call: in-process callers (tests, notebooks) do not pile them up
        log.removeHandler(handler)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
