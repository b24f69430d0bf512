"""A pytest plugin (``-p tests.localization_crosscheck``): every ``localize_all`` / ``localize_tag``
call computes the fast path's table and the reference's and fails unless they are equal (or both
raise the same message). Used by tests/test_fast_localization.py on the core test modules; writes
the number of comparisons to ``$TAGMAP_CROSSCHECK_RECORD``."""

from __future__ import annotations

import json
import os

from tagmap.localization import proposals

COUNTS = {"compared": 0, "rows": 0}
_ALL = proposals.localize_all
_TAG = proposals.localize_tag


def _both(fast, reference):
    try:
        got = fast()
    except Exception as exc:  # the reference must fail the same way
        try:
            reference()
        except type(exc) as ref_exc:
            assert str(ref_exc) == str(exc)
            COUNTS["compared"] += 1
            raise
        raise AssertionError(f"the fast path raised {exc!r}, the reference did not") from None
    ref = reference()
    assert got.equals(ref), f"fast path:\n{got.to_pylist()}\nreference:\n{ref.to_pylist()}"
    COUNTS["compared"] += 1
    COUNTS["rows"] += ref.num_rows
    return got


def localize_all(tm, params=None, progress=False, tags=None, frustum_voxels=None, **kw):
    if frustum_voxels is not None or kw.get("reference"):
        return _ALL(tm, params, progress, tags, frustum_voxels, **kw)
    return _both(
        lambda: _ALL(tm, params, progress, tags, **kw), lambda: _ALL(tm, params, progress, tags, reference=True)
    )


def localize_tag(tm, tag, params=None, **kw):
    if kw.get("reference"):
        return _TAG(tm, tag, params, **kw)
    return _both(lambda: _TAG(tm, tag, params, **kw), lambda: _TAG(tm, tag, params, reference=True))


proposals.localize_all = localize_all
proposals.localize_tag = localize_tag


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get("TAGMAP_CROSSCHECK_RECORD")
    if path:
        with open(path, "w") as f:
            json.dump(COUNTS, f)
