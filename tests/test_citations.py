"""Code cites only files that are in the repository (issue 19): no "DECISIONS" (a file outside
it), and every docs/NAME.md a module, test or benchmark names exists."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("tagmap", "pipeline", "tests", "benchmarks") for p in (REPO / d).rglob("*.py")]
HERE = Path(__file__).resolve()


def test_no_citation_of_a_file_outside_the_repository():
    cited = [f"{p.relative_to(REPO)}:{i}" for p in SOURCES if p != HERE
             for i, line in enumerate(p.read_text().splitlines(), 1) if "DECISIONS" in line]  # fmt: skip
    assert cited == [], "cite the doc in docs/ that states the rule"


def test_every_cited_doc_exists():
    # (another project's docs are named with it: "strayrobots/scanner ``docs/format.md``")
    pattern = re.compile(r"(?<![/\w])(?<!scanner ``)docs/[a-z][\w-]*\.md")
    docs = {m for p in SOURCES if p != HERE for m in pattern.findall(p.read_text())}
    assert docs and sorted(d for d in docs if not (REPO / d).is_file()) == []
