"""Run every benchmark (benchmarks/bench_*.py) in turn and print its tables.

Each benchmark module exposes ``main(argv=None)``; this runner passes ``--quick`` when called with
``--quick``. Benchmarks print figures; they are never timed tests.
(bench_llm: fresh-process ``tagmap ask --no-llm`` < 3 s, warm query < 100 ms, baseline vs plain MiniLM.)
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    only = [a for a in argv if not a.startswith("-")]
    flags = [a for a in argv if a.startswith("-")]
    failed = []
    for path in sorted(HERE.glob("bench_*.py")):
        if only and not any(o in path.stem for o in only):
            continue
        print(f"\n=== {path.stem} ===", flush=True)
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        t0 = time.perf_counter()
        try:
            spec.loader.exec_module(module)
            module.main(flags)
        except SystemExit as exc:
            if exc.code not in (0, None):
                failed.append(path.stem)
        except Exception as exc:  # report and go on with the other benchmarks
            print(f"{path.stem} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            failed.append(path.stem)
        print(f"({path.stem}: {time.perf_counter() - t0:.1f} s)", flush=True)
    if failed:
        print(f"\nfailed benchmarks: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
