"""Localization on hand-built cases with answers known by construction, plus the DBSCAN proof.

The oracle for "voxels in a frustum" is written here independently of tagmap.localization: every
global-grid voxel centre of a generous region is projected with docs/conventions.md's formula.
"""

from __future__ import annotations

import math

import duckdb
import numpy as np
import pandas as pd
import pytest
from sklearn.cluster import DBSCAN
from viewpoint_helpers import viewpoint_table

from tagmap.errors import TagmapError
from tagmap.localization.clustering import grid_dbscan, multi_level_dbscan
from tagmap.localization.engine import level_threshold
from tagmap.localization.index import FrustumIndex
from tagmap.localization.options import LocalizationOptions
from tagmap.localization.proposals import localize_all, localize_tag
from tagmap.mapdir import artifacts
from tagmap.tag_map import TagMap
from tagmap.viewpoints import ViewpointTable, look_at

S = 0.2  # voxel size of the default grid
PAPER = LocalizationOptions.preset("paper")  # the assertions below are the paper algorithm's


def table(poses, far=4.0, fx=200.0, w=100, h=100, cx=None, cy=None, kept=None, ids=None) -> ViewpointTable:
    return viewpoint_table(poses, fx=fx, width=w, height=h, cx=cx, cy=cy, far=far, kept=kept, ids=ids)


def oracle_voxels(vt: ViewpointTable, row: int, far: float, s: float = S) -> set[tuple[int, int, int]]:
    """Global-grid voxels whose centre projects inside the image with near <= z <= far."""
    c = vt.T_world_cam[row, :3, 3]
    g = [np.arange(math.floor((c[a] - far - 1) / s), math.ceil((c[a] + far + 1) / s)) for a in range(3)]
    ijk = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    X = (ijk + 0.5) * s
    Xc = (X - c) @ vt.T_world_cam[row, :3, :3]  # R^T (X - t)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = vt.fx[row] * Xc[:, 0] / z + vt.cx[row]
        v = vt.fy[row] * Xc[:, 1] / z + vt.cy[row]
    inside = (z >= vt.near_m[row]) & (z <= far) & (u >= 0) & (u <= vt.width[row]) & (v >= 0) & (v <= vt.height[row])
    return set(map(tuple, ijk[inside]))


def extent(voxels: set) -> tuple[np.ndarray, np.ndarray]:
    c = (np.array(sorted(voxels)) + 0.5) * S
    lo, hi = c.min(0), c.max(0)
    flat = hi - lo < 1e-12
    return np.where(flat, lo - S / 2, lo), np.where(flat, hi + S / 2, hi)


def box(row) -> np.ndarray:
    return np.array([row["xmin"], row["ymin"], row["zmin"], row["xmax"], row["ymax"], row["zmax"]])


def rows_of(t) -> list[dict]:
    return t.to_pylist()


# --- the frustum ---------------------------------------------------------------------------------------
def test_frustum_voxels_match_projection_oracle():
    vt = table(
        [look_at([0.3, -0.1, 1.0], [1, 0.4, -0.2]), look_at([0, 0, 0], [0, 0, 1], up=(0, -1, 0))],
        far=2.5,
        cx=30.0,
        cy=70.0,
    )
    from tests.localization_reference import frustum_voxel_ijk

    index = FrustumIndex.build(vt, [0, 1], PAPER.voxel_voting.replace(far_cap_m=2.5))
    for row in range(2):
        got = frustum_voxel_ijk(vt, row, 0.2, 2.5, S)
        assert set(map(tuple, got)) == oracle_voxels(vt, row, 2.5)  # the reference engine's voxels
        assert len(got) > 100
        lin = index.lin[index.offsets[row] : index.offsets[row + 1]]
        assert set(map(tuple, index.ijk_of(lin))) == oracle_voxels(vt, row, 2.5)  # the grid engine's


def test_principal_point_off_centre_shifts_the_frustum():
    # identity pose: camera axes are world axes, looking along +z. With cx = 0 the principal
    # point is the left image edge, so the frustum holds only x >= 0.
    far, fx, w = 3.0, 100.0, 100
    centred = table([np.eye(4)], far=far, fx=fx, w=w, h=w)
    left = table([np.eye(4)], far=far, fx=fx, w=w, h=w, cx=0.0)
    params = LocalizationOptions.preset("paper", levels=(0.0,))
    pc = rows_of(localize_all(TagMap.from_dict(centred, {"x": ["v0"]}), params))
    pl = rows_of(localize_all(TagMap.from_dict(left, {"x": ["v0"]}), params))
    assert len(pc) == len(pl) == 1
    # centred: x in [-far w / (2 fx), +far w / (2 fx)] = [-1.5, 1.5], centres within half a voxel
    assert pc[0]["xmin"] == pytest.approx(-1.5 + S / 2, abs=S / 2 + 1e-9)
    assert pc[0]["xmax"] == pytest.approx(1.5 - S / 2, abs=S / 2 + 1e-9)
    assert pc[0]["xmin"] == pytest.approx(-pc[0]["xmax"])
    # cx = 0: x in [0, far w / fx] = [0, 3]; the first voxel centre right of 0 is 0.1
    assert pl[0]["xmin"] == pytest.approx(0.1)
    assert pl[0]["xmax"] == pytest.approx(3.0 - S / 2, abs=S / 2 + 1e-9)
    # y is unchanged by cx
    assert (pl[0]["ymin"], pl[0]["ymax"]) == pytest.approx((pc[0]["ymin"], pc[0]["ymax"]))


# --- hand-built localization ------------------------------------------------------------------------------
@pytest.fixture
def crossing():
    """A at the origin looking +x; B at (2, -2, 0) looking +y: they cross around (2, 0, 0)."""
    vt = table(
        [look_at([0, 0, 0], [1, 0, 0]), look_at([2, -2, 0], [0, 1, 0]), look_at([50, 50, 0], [1, 0, 0])], far=4.0
    )
    return vt


def test_two_frusta_crossing_give_a_box_where_they_cross(crossing):
    tm = TagMap.from_dict(crossing, {"mug": {"v0": 0.9, "v1": 0.5}})
    props = rows_of(localize_all(tm, PAPER))
    # levels 0/0.25/0.5 keep votes >= 1 (the union, one cluster containing the crossing) and are
    # suppressed; 0.75 keeps votes >= 2: the crossing itself
    assert len(props) == 1
    p = props[0]
    assert p["proposal_id"] == "mug#0" and p["votes"] == 2 and p["level"] == pytest.approx(0.75)
    both = oracle_voxels(crossing, 0, 4.0) & oracle_voxels(crossing, 1, 4.0)
    lo, hi = extent(both)
    np.testing.assert_allclose(box(p), np.r_[lo, hi], atol=1e-9)
    assert p["n_voxels"] == len(both)
    # by hand: the crossing is about x in [1.5, 2.5], |y| <= 0.5, |z| <= 0.5 around (2, 0, 0)
    np.testing.assert_allclose((box(p)[:3] + box(p)[3:]) / 2, [2.0, 0.0, 0.0], atol=0.25)
    assert np.all(box(p)[3:] - box(p)[:3] < 1.6)


def test_containment_suppression_keeps_a_separate_lower_level_cluster(crossing):
    tm = TagMap.from_dict(crossing, {"mug": ["v0", "v1", "v2"]})
    props = rows_of(localize_all(tm, PAPER))
    assert [p["proposal_id"] for p in props] == ["mug#0", "mug#1"]
    top, lone = props
    assert top["votes"] == 2 and top["level"] == pytest.approx(0.75)
    # v2 stands alone: its frustum is a cluster at levels 0, 0.25 and 0.5 (all need 1 vote), the
    # three boxes are equal, and the highest level survives; it contains no 0.75 box, so it stays
    assert lone["votes"] == 1 and lone["level"] == pytest.approx(0.5)
    lo, hi = extent(oracle_voxels(crossing, 2, 4.0))
    np.testing.assert_allclose(box(lone), np.r_[lo, hi], atol=1e-9)
    assert lone["n_voxels"] == len(oracle_voxels(crossing, 2, 4.0))
    # the union of v0 and v1 (levels 0-0.5) contains the crossing and was removed
    assert top["n_voxels"] == len(oracle_voxels(crossing, 0, 4.0) & oracle_voxels(crossing, 1, 4.0))


def test_a_tag_seen_from_one_viewpoint():
    vt = table([look_at([1, 1, 1], [0, 1, 0])], far=3.0)
    props = rows_of(localize_all(TagMap.from_dict(vt, {"door": ["v0"]}), PAPER))
    assert len(props) == 1
    p = props[0]
    # every level needs 1 vote: four equal boxes, the highest level survives
    assert p["votes"] == 1 and p["level"] == pytest.approx(0.75)
    lo, hi = extent(oracle_voxels(vt, 0, 3.0))
    np.testing.assert_allclose(box(p), np.r_[lo, hi], atol=1e-9)
    assert p["ymin"] > 1.0 and p["ymax"] <= 1.0 + 3.0


def test_level_thresholds_and_integer_votes():
    assert [level_threshold(x, 7) for x in (0.0, 0.25, 0.5, 0.75)] == [1, 2, 4, 6]
    assert [level_threshold(x, 1) for x in (0.0, 0.25, 0.5, 0.75)] == [1, 1, 1, 1]
    assert level_threshold(0.1, 30) == 3  # 0.1 * 30 = 3.0000000000000004 must not round up to 4
    # four cameras side by side looking the same way: votes grow towards the shared middle
    poses = [look_at([0, y, 0], [1, 0, 0]) for y in (0.0, 0.3, 0.6, 0.9)]
    vt = table(poses, far=4.0)
    t = localize_all(TagMap.from_dict(vt, {"wall": ["v0", "v1", "v2", "v3"]}), PAPER)
    assert str(t.schema.field("votes").type) == "int32" and str(t.schema.field("level").type) == "float"
    assert set(t.column("votes").to_pylist()) <= {1, 2, 3}
    ranked = t.to_pylist()
    key = [(-r["votes"], -r["n_voxels"], r["xmin"], r["ymin"], r["zmin"]) for r in ranked]
    assert key == sorted(key)
    assert ranked[0]["votes"] == 3  # ceil(0.75 * 4)


def test_kept_false_never_votes_and_nan_far_uses_the_cap(crossing):
    tm = TagMap.from_dict(crossing, {"mug": ["v0", "v1", "v2"]})
    dropped = crossing.select(np.arange(3))
    dropped.kept[2] = False
    a = localize_all(TagMap.from_dict(dropped, {"mug": ["v0", "v1", "v2"]}), PAPER)
    b = localize_all(TagMap.from_dict(crossing, {"mug": ["v0", "v1"]}), PAPER)
    assert a.equals(b) and a.num_rows == 1
    assert localize_all(tm, PAPER).num_rows == 2

    nan_far = table([look_at([0, 0, 0], [1, 0, 0])], far=np.nan)
    capped = table([look_at([0, 0, 0], [1, 0, 0])], far=3.0)
    p = LocalizationOptions.preset("paper", far_cap_m=3.0)
    assert localize_all(TagMap.from_dict(nan_far, {"t": ["v0"]}), p).equals(
        localize_all(TagMap.from_dict(capped, {"t": ["v0"]}), p)
    )
    far = table([look_at([0, 0, 0], [1, 0, 0])], far=8.0)
    assert localize_all(TagMap.from_dict(far, {"t": ["v0"]}), p).equals(
        localize_all(TagMap.from_dict(capped, {"t": ["v0"]}), p)
    )


def test_refuses_a_frustum_that_needs_too_many_voxels():
    vt = table([look_at([0, 0, 0], [1, 0, 0])], far=100.0)
    tm = TagMap.from_dict(vt, {"sky": ["v0"]})
    with pytest.raises(TagmapError, match="max_frustum_voxels"):
        localize_all(tm, LocalizationOptions.preset("paper", far_cap_m=100.0, max_frustum_voxels=100_000))
    with pytest.raises(TagmapError, match="voxel_size_m"):
        LocalizationOptions.preset("paper", voxel_size_m=0)


def test_confidence_weighting_and_top_k(crossing):
    tm = TagMap.from_dict(crossing, {"mug": {"v0": 0.9, "v1": 0.5, "v2": 0.2}})
    t = localize_all(tm, LocalizationOptions.preset("paper", weight_by_confidence=True))
    assert "score" in t.column_names and str(t.schema.field("score").type) == "float"
    top = t.to_pylist()[0]
    assert top["votes"] == 2  # unweighted
    assert top["score"] == pytest.approx(1.4, rel=1e-6)  # 0.9 + 0.5 where the frusta cross
    assert "score" not in localize_all(tm, PAPER).column_names
    # top-2 by confidence drops v2 (0.2): only the crossing remains
    k2 = localize_all(tm, LocalizationOptions.preset("paper", top_k=2))
    assert k2.equals(localize_all(TagMap.from_dict(crossing, {"mug": ["v0", "v1"]}), PAPER))


def test_deterministic_and_independent_of_order_and_of_other_tags(crossing):
    tags = {"mug": ["v0", "v1", "v2"], "lamp": ["v1"], "cup": ["v0", "v2"]}
    tm = TagMap.from_dict(crossing, tags)
    a = localize_all(tm, PAPER)
    assert a.equals(localize_all(tm, PAPER))
    # rows sorted by tag then k
    pids = a.column("proposal_id").to_pylist()
    assert a.column("tag").to_pylist() == sorted(a.column("tag").to_pylist())
    assert pids == sorted(pids, key=lambda p: (p.rsplit("#", 1)[0], int(p.rsplit("#", 1)[1])))
    # reversed viewpoint order and tag insertion order give the same table
    rev = crossing.select(np.arange(3)[::-1])
    b = localize_all(TagMap.from_dict(rev, dict(reversed(list(tags.items())))), PAPER)
    assert a.equals(b)
    # one tag alone equals its rows of the all-tag call
    one = localize_tag(tm, "mug", PAPER)
    assert one.equals(a.filter(pa_equal(a, "tag", "mug")))
    with pytest.raises(TagmapError, match="not in the map"):
        localize_tag(tm, "sofa", PAPER)
    # the reference engine counts votes by bincount over all voxels or by sorting: the same table
    import tests.localization_reference as ref

    for params in (PAPER, LocalizationOptions.preset("paper", weight_by_confidence=True)):
        tables = []
        for ratio in (0, 10**9):
            old, ref._BINCOUNT_RATIO = ref._BINCOUNT_RATIO, ratio
            try:
                tables.append(localize_all(tm, params, engine=ref.ReferenceEngine()))
            finally:
                ref._BINCOUNT_RATIO = old
        assert tables[0].equals(tables[1]) and tables[0].num_rows >= 3
        assert tables[0].equals(localize_all(tm, params))


def pa_equal(t, col, value):
    import pyarrow.compute as pc

    return pc.equal(t.column(col), value)


def test_shared_frustum_voxels_are_computed_once_per_viewpoint(crossing):
    index = FrustumIndex.build(crossing, [0, 1, 1, 0], PAPER.voxel_voting)
    assert index.rows.tolist() == [0, 1] and index.pos_of_row.tolist() == [0, 1, -1]
    back = set(map(tuple, index.ijk_of(index.lin[index.offsets[1] : index.offsets[2]])))
    assert back == oracle_voxels(crossing, 1, 4.0)


# --- DBSCAN equivalence ------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_grid_dbscan_equals_sklearn(seed):
    rng = np.random.default_rng(seed)
    for _ in range(12):
        ext = int(rng.integers(3, 16))
        ijk = np.unique(rng.integers(0, ext, size=(int(rng.integers(1, 500)), 3)), axis=0)
        rng.shuffle(ijk)
        eps = float(rng.choice([0.5, 1.0, 1.5, 2.0, 2.5]))
        ms = int(rng.integers(1, 12))
        ref = DBSCAN(eps=eps, min_samples=ms).fit(ijk.astype(float)).labels_
        # labels equal exactly (same numbering), through the dense path and the sorted-key path
        np.testing.assert_array_equal(grid_dbscan(ijk, eps, ms), ref)
        np.testing.assert_array_equal(grid_dbscan(ijk, eps, ms, dense_limit=0), ref)
        # and in metres on the voxel centres with the default eps = 2 voxels
        if eps == 2.0:
            metres = DBSCAN(eps=0.4 * (1 + 1e-9), min_samples=ms).fit((ijk + 0.5) * S).labels_
            np.testing.assert_array_equal(grid_dbscan(ijk, 0.4 / S, ms), metres)


def test_multi_level_dbscan_equals_sklearn_per_level():
    rng = np.random.default_rng(7)
    for _ in range(10):
        ijk = np.unique(rng.integers(0, 14, size=(600, 3)), axis=0)
        votes = rng.integers(1, 6, len(ijk))
        member = np.stack([votes >= t for t in (1, 2, 3, 5)])
        for dense_limit in (1 << 23, 0):
            lab = multi_level_dbscan(ijk, member, 2.0, 5, dense_limit=dense_limit)
            for level in range(4):
                idx = np.flatnonzero(member[level])
                ref = DBSCAN(eps=2.0, min_samples=5).fit(ijk[idx].astype(float)).labels_
                np.testing.assert_array_equal(lab[level, idx], ref)
                assert np.all(lab[level, ~member[level]] == -1)


# --- artifacts round trip ------------------------------------------------------------------------------------
def test_proposals_round_trip_with_duckdb_and_pandas(tmp_path, crossing):
    tm = TagMap.from_dict(crossing, {"mug": ["v0", "v1", "v2"], "lamp": ["v1"]})
    t = localize_all(tm, PAPER)
    path = tmp_path / "proposals.parquet"
    artifacts.write_proposals(path, t)
    assert artifacts.read_proposals(path).equals(t)
    df = pd.read_parquet(path)
    assert list(df.columns[:11]) == [
        "tag",
        "proposal_id",
        "votes",
        "level",
        "xmin",
        "ymin",
        "zmin",
        "xmax",
        "ymax",
        "zmax",
        "n_voxels",
    ]
    assert df["votes"].dtype == np.int32 and df["xmin"].dtype == np.float64
    rows = duckdb.sql(f"SELECT proposal_id, votes, xmin FROM '{path}' ORDER BY votes DESC, proposal_id").fetchall()
    assert rows[0][0] == "mug#0" and rows[0][1] == 2
    assert len(rows) == t.num_rows
    np.testing.assert_allclose(sorted(r[2] for r in rows), sorted(df["xmin"]))
    assert not list(tmp_path.glob(".*.tmp"))
