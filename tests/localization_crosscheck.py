"""A pytest plugin (``-p tests.localization_crosscheck``): every ``localize_all`` / ``localize_tag``
call computes the grid engine's table and the reference engine's (tests/localization_reference.py)
and fails unless they are equal (or both raise the same message; NaN equals NaN). Used by
tests/test_fast_localization.py on the core test modules; writes the number of comparisons to
``$TAGMAP_CROSSCHECK_RECORD``."""

from __future__ import annotations

import json
import os

import pyarrow as pa

from tagmap.localization import proposals
from tests.localization_reference import ReferenceEngine

REFERENCE = ReferenceEngine()
COUNTS = {"compared": 0, "rows": 0}
_ALL = proposals.localize_all
_TAG = proposals.localize_tag


def tables_equal(a, b) -> bool:
    """``Table.equals`` with NaN equal to NaN (a region tag's ``score`` is NaN): the same schema,
    the same strings, the same bits of every numeric column."""
    if a.schema != b.schema or a.num_rows != b.num_rows:
        return False
    for name in a.column_names:
        x, y = a.column(name).combine_chunks(), b.column(name).combine_chunks()
        if x.null_count or y.null_count or not (pa.types.is_floating(x.type) or pa.types.is_integer(x.type)):
            if x.to_pylist() != y.to_pylist():
                return False
        elif x.to_numpy().tobytes() != y.to_numpy().tobytes():
            return False
    return True


def _both(grid, reference):
    try:
        got = grid()
    except Exception as exc:  # the reference must fail the same way
        try:
            reference()
        except type(exc) as ref_exc:
            assert str(ref_exc) == str(exc)
            COUNTS["compared"] += 1
            raise
        raise AssertionError(f"the grid engine raised {exc!r}, the reference did not") from None
    ref = reference()
    assert tables_equal(got, ref), f"grid engine:\n{got.to_pylist()}\nreference:\n{ref.to_pylist()}"
    COUNTS["compared"] += 1
    COUNTS["rows"] += ref.num_rows
    return got


def localize_all(tm, params=None, progress=False, tags=None, **kw):
    if kw.get("engine") is not None:
        return _ALL(tm, params, progress, tags, **kw)
    return _both(
        lambda: _ALL(tm, params, progress, tags, **kw), lambda: _ALL(tm, params, progress, tags, engine=REFERENCE)
    )


def localize_tag(tm, tag, params=None, **kw):
    if kw.get("engine") is not None:
        return _TAG(tm, tag, params, **kw)
    return _both(lambda: _TAG(tm, tag, params, **kw), lambda: _TAG(tm, tag, params, engine=REFERENCE))


proposals.localize_all = localize_all
proposals.localize_tag = localize_tag


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get("TAGMAP_CROSSCHECK_RECORD")
    if path:
        with open(path, "w") as f:
            json.dump(COUNTS, f)
