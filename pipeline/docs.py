"""The commented ``[BuildTagMap]`` section of luigi.cfg and the parameter table of
docs/pipeline.md, generated from the stage options classes (``tagmap.stages.options``).

``python -m pipeline.docs --write`` rewrites both; ``--check`` (and a test) fails when they drift.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tagmap.options import OptionField
from tagmap.stages.options import STAGE_OPTIONS

CFG_BEGIN = "# --- generated from tagmap/stages/options.py by `python -m pipeline.docs --write`; do not edit ---"
CFG_END = "# --- end of the generated options ---"
DOC_BEGIN = "<!-- generated from tagmap/stages/options.py by `python -m pipeline.docs --write`; do not edit -->"
DOC_END = "<!-- end of the generated options -->"
REPO = Path(__file__).resolve().parent.parent
LUIGI_CFG = Path(__file__).resolve().parent / "luigi.cfg"
PIPELINE_DOC = REPO / "docs" / "pipeline.md"
STAGE_TITLES = {
    "ingest": "1 ingest",
    "poses": "2 poses (SfM)",
    "keyframes": "2b keyframes",
    "mesh": "3 mesh",
    "depth": "4 depth statistics and filter",
    "tagging": "5 tagging",
    "export": "6 export",
    "pose_graph": "7 pose graph",
    "proposals": "8 proposals (localization)",
}


def _shown(f: OptionField) -> str:
    value = f.default if f.default is not None else f.example
    return f.format(value) if value is not None else ""


def _experimental_notes(f: OptionField) -> list[str]:
    """'experimental ...' for an option or choices that were measured and lost (hidden from --help)."""
    if f.experimental:
        return ["experimental: docs/localization.md"]
    if f.experimental_choices:
        return [f"{' and '.join(f.experimental_choices)} experimental: docs/localization.md"]
    return []


def render_cfg_section() -> str:
    """The commented option lines of luigi.cfg's [BuildTagMap] section."""
    lines = [CFG_BEGIN]
    seen: set[str] = set()
    for stage, cls in STAGE_OPTIONS.items():
        fields = [f for f in cls.option_fields() if f.name not in seen]
        if not fields:
            continue
        head = f"# --- {STAGE_TITLES[stage]} ({cls.__name__}) "
        lines += ["#", head + "-" * max(3, 100 - len(head))]
        current = None
        for f in fields:
            seen.add(f.name)
            if f.group is not None and f.group != current:  # a GroupedOptions class: a line per group
                lines.append(f"# {cls.group_help(f.group)}")
            current = f.group
            notes = []
            choices = f.choice_values()
            if choices is not None:
                notes.append("one of " + " | ".join(choices))
            notes += _experimental_notes(f)
            if f.default is None:
                notes.append("unset by default; an example value below")
            if f.config is not None:
                notes.append(f"also [{f.config[0]}] {f.config[1]}")
            if not f.significant:
                notes.append("not hashed")
            lines.append(f"# {f.name}: {f.help}" + (f" ({'; '.join(notes)})" if notes else ""))
            lines.append(f"# {f.name}: {_shown(f)}".rstrip())
    lines.append(CFG_END)
    return "\n".join(lines)


def render_parameter_table() -> str:
    """The Markdown table of every pipeline parameter (docs/pipeline.md)."""
    rows = [
        DOC_BEGIN,
        "",
        "| parameter (flag) | stage | default | hashed | meaning |",
        "| --- | --- | --- | --- | --- |",
    ]
    seen: dict[str, str] = {}
    for stage, cls in STAGE_OPTIONS.items():
        for f in cls.option_fields():
            if f.name in seen:
                continue
            users = [s for s, c in STAGE_OPTIONS.items() if f.name in {g.name for g in c.option_fields()}]
            seen[f.name] = stage
            default = f.format(f.default) if f.default is not None else "unset"
            meaning = f.help.replace("|", "/")
            choices = f.choice_values()
            if choices is not None:
                meaning += f" ({', '.join(choices)})"
            meaning += "".join(f" ({note})" for note in _experimental_notes(f))
            rows.append(
                f"| `{f.name}` (`{f.flag}`) | {', '.join(users)} | `{default}` | "
                f"{'yes' if f.significant else 'no'} | {meaning} |"
            )
    rows += ["", DOC_END]
    return "\n".join(rows)


def _replace_block(text: str, begin: str, end: str, block: str, where: Path) -> str:
    if begin not in text or end not in text:
        raise SystemExit(f"{where}: the markers of the generated block are missing ({begin!r} ... {end!r})")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + block + tail


def generated_files() -> dict[Path, str]:
    """The expected contents of luigi.cfg and docs/pipeline.md."""
    cfg = _replace_block(LUIGI_CFG.read_text(), CFG_BEGIN, CFG_END, render_cfg_section(), LUIGI_CFG)
    out = {LUIGI_CFG: cfg}
    if PIPELINE_DOC.exists():  # a checkout (not an installed wheel)
        doc = _replace_block(PIPELINE_DOC.read_text(), DOC_BEGIN, DOC_END, render_parameter_table(), PIPELINE_DOC)
        out[PIPELINE_DOC] = doc
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.docs", description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", action="store_true", help="rewrite luigi.cfg and docs/pipeline.md")
    group.add_argument("--check", action="store_true", help="exit 1 when either differs from the options")
    args = parser.parse_args(argv)
    stale = [p for p, text in generated_files().items() if p.read_text() != text]
    if args.write:
        for p, text in generated_files().items():
            p.write_text(text)
        print("\n".join(f"wrote {p}" for p in stale) or "up to date")
        return 0
    for p in stale:
        print(f"{p}: out of date with tagmap/stages/options.py; run python -m pipeline.docs --write", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
