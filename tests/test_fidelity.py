"""Issue 13's localization options on constructed cases with answers known by hand: surface grids
and surface-aware voting, DBSCAN at exactly eps, vote peaks, explain / no suppression, the ratio
score, the box margin, depth holes, room tags inferred from objects and region tags.

The paper's algorithm keeps its own tests (test_localize.py, test_paper_preset.py: the paper preset)."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from viewpoint_helpers import viewpoint_table

from tagmap.depth import depth_statistics
from tagmap.errors import InputError
from tagmap.localization.engine import recipe
from tagmap.localization.fast import GridEngine
from tagmap.localization.grid import pack_keys
from tagmap.localization.index import FrustumIndex
from tagmap.localization.options import PAPER, LocalizationOptions
from tagmap.localization.proposals import build_index, localize_all, tag_columns
from tagmap.mapdir import artifacts
from tagmap.resources import data_dir
from tagmap.rooms import INFERRED, infer_room_tags, read_room_rules, region_tag_names, room_tag_names
from tagmap.surface import STEP_M, GridLayout, decode_depth_grid, encode_depth_grid, surface_keep
from tagmap.tag_map import TagMap
from tagmap.viewpoints import ViewpointTable, look_at

S = 0.2
L = LocalizationOptions


def table(poses, far=6.0, fx=100.0, w=100, h=100, grids=None) -> ViewpointTable:
    return viewpoint_table(poses, fx=fx, width=w, height=h, far=far, depth_grid=grids)


# --- surface grids ---------------------------------------------------------------------------------
def test_grid_codes_round_down_low_and_up_high_percentiles_and_mark_holes():
    depth = np.full((12, 16), 2.0)
    depth[:6, :8] = 0.0  # the top-left quarter has no depth
    depth[6:, 8:] = np.linspace(1.01, 3.03, 6 * 8).reshape(6, 8)
    layout = GridLayout(2, 2, (0, 100))
    blob = encode_depth_grid(depth, layout)
    assert len(blob) == layout.nbytes == 4 + 2 + 8
    got, g = decode_depth_grid(blob)
    assert got == layout
    assert np.isnan(g[:, 0, 0]).all()  # the hole
    np.testing.assert_allclose(g[:, 0, 1], [2.0, 2.0], atol=STEP_M)
    lo, hi = g[0, 1, 1], g[1, 1, 1]
    assert lo <= 1.01 < lo + STEP_M and hi - STEP_M < 3.03 <= hi  # the band never shrinks


def test_grid_layouts_beyond_256_bytes_are_refused_and_specs_parse():
    assert GridLayout().nbytes == 230
    with pytest.raises(ValueError, match="256"):
        GridLayout(16, 8, (0, 100))  # 262 B
    assert GridLayout.from_spec("16x7") == GridLayout() and GridLayout.from_spec("none") is None
    assert GridLayout.from_spec("16x12:0") == GridLayout(16, 12, (0,))
    from tagmap.stages.options import DepthOptions

    with pytest.raises(InputError, match=r"--depth-grid '16x8': needs 262 bytes"):
        DepthOptions(depth_grid="16x8")
    with pytest.raises(InputError, match="COLSxROWS"):
        DepthOptions(depth_grid="sixteen")


def test_surface_keep_keeps_the_band_and_hole_cells_follow_the_rule():
    depth = np.full((10, 10), 3.0)
    depth[:, :5] = 0.0  # left half: holes
    blob = encode_depth_grid(depth, GridLayout(2, 1, (0, 100)))
    z = np.array([1.0, 2.9, 3.0, 3.3, 5.0])
    right = np.stack([0.1 * z, np.zeros(5), z], axis=1)  # the right half's rays (x > 0)
    left = np.stack([-0.1 * z, np.zeros(5), z], axis=1)
    keep = surface_keep(right, 10, 10, 5, 5, 10, 10, blob, front_m=0.2, back_m=0.4)
    # band [3.0 - 0.2, 3.0 + 0.4]: 1.0 (free space in front) and 5.0 (hidden behind) do not vote
    np.testing.assert_array_equal(keep, [False, True, True, True, False])
    assert surface_keep(left, 10, 10, 5, 5, 10, 10, blob, 0.2, 0.4, holes="frustum").all()
    assert not surface_keep(left, 10, 10, 5, 5, 10, 10, blob, 0.2, 0.4, holes="skip").any()


def wall_views(with_grid: bool, far: float = 8.0):
    """Four cameras near x = 0 looking along +y at a wall at y = 4 (depth to the wall per pixel)."""
    poses = [look_at((0.0, -0.3 * k, 1.5), (0.05 * (k - 1.5), 1.0, 0.0)) for k in range(4)]
    grids = None
    if with_grid:
        grids = []
        u, v = np.meshgrid(np.arange(100) + 0.5, np.arange(100) + 0.5)
        for T in poses:
            d = np.stack([(u - 50) / 100, (v - 50) / 100, np.ones_like(u)], -1) @ T[:3, :3].T
            grids.append(encode_depth_grid((4.0 - T[1, 3]) / d[..., 1]))  # z-depth of the plane y = 4
    return table(poses, far=far, grids=grids)


def wall_map(with_grid: bool, far: float = 8.0) -> TagMap:
    return TagMap(wall_views(with_grid, far), ["picture"] * 4, [f"v{i}" for i in range(4)])


def test_surface_voting_votes_only_near_the_seen_wall_and_falls_back_without_grids():
    tm = wall_map(with_grid=True)
    frustum = localize_all(tm, L(suppression="none")).to_pandas()
    surface = localize_all(tm, L(suppression="none", voting="surface", surface_far="plane")).to_pandas()
    # frustum votes reach from the cameras to the far plane; the surface band hugs y = 4
    # (band 0.2 m in front, 0.4 m behind, voxel centres up to half a voxel off)
    assert frustum.ymin.min() < 2.0
    assert surface.ymin.min() >= 4.0 - 0.2 - S / 2 - 0.05 and surface.ymax.max() <= 4.0 + 0.4 + S / 2
    # a map without the column: surface voting is the paper's voting, row for row
    plain = wall_map(with_grid=False)
    a = localize_all(plain, L()).to_pandas()
    b = localize_all(plain, L(voting="surface")).to_pandas()
    assert a.equals(b)


def test_surface_far_grid_reaches_a_surface_beyond_the_far_plane():
    # far plane 3 m (as if p80 were short), the wall 4-5 m away along the rays
    tm = wall_map(with_grid=True, far=3.0)
    plane = localize_all(tm, L(voting="surface", surface_far="plane"))
    grid = localize_all(tm, L(voting="surface", surface_far="grid")).to_pandas()
    # surface_far="plane": the frusta end before the wall, so nothing is in any surface band
    assert plane.num_rows == 0
    assert len(grid) >= 1 and grid.ymin.min() >= 3.7 and grid.ymax.max() <= 4.0 + 0.4 + S / 2


def test_viewpoints_with_grids_round_trip_and_old_files_read_none(tmp_path):
    vt = wall_views(with_grid=True)
    vt.depth_grid[1] = None
    p = artifacts.write_viewpoints(tmp_path / "viewpoints.parquet", vt)
    back = artifacts.read_viewpoints(p)
    assert back.depth_grid[0] == vt.depth_grid[0] and back.depth_grid[1] is None
    assert back[0].depth_grid == vt.depth_grid[0]
    # a file without the column (written before schema 1.1) loads with no grids
    t = pq.read_table(p).drop_columns(["depth_grid"])
    pq.write_table(t.replace_schema_metadata(None), tmp_path / "old.parquet")
    old = artifacts.read_viewpoints(tmp_path / "old.parquet")
    assert all(g is None for g in old.depth_grid)


# --- hand-made vote fields -----------------------------------------------------------------------
def vote_field(blocks: list[tuple[tuple[int, int, int], tuple[int, int, int], int]]):
    """Hand-made frusta where block (lo, hi, n) is voted by viewpoints 0..n-1 (inclusive cell
    ranges; overlapping blocks add up): viewpoint row -> its voxels, and the rows."""
    cells: dict[int, list] = {}
    for lo, hi, n in blocks:
        g = [np.arange(lo[a], hi[a] + 1) for a in range(3)]
        ijk = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
        for r in range(n):
            cells.setdefault(r, []).append(ijk)
    return {r: np.concatenate(v) for r, v in cells.items()}, np.array(sorted(cells))


def reference_state(cells: dict[int, np.ndarray]):
    """The reference engine's state (tests/localization_reference.py) of the same hand-made frusta."""
    from tests.localization_reference import FrustumVoxels

    every = np.unique(np.concatenate(list(cells.values())), axis=0)
    keys = pack_keys(every)  # sorted: the keys are monotone in (i, j, k)
    ids = {r: np.sort(np.searchsorted(keys, pack_keys(c))).astype(np.int32) for r, c in cells.items()}
    return FrustumVoxels(S, keys, every, ids)


def propose(cells, rows, weights=None, **options):
    """A tag seen by ``rows`` of a hand-made vote field (``vote_field``), localized by the grid
    engine (returned) and by the reference engine (which must agree); every viewpoint of the field
    is a kept view (the ratio score's evidence)."""
    from tests.localization_reference import ReferenceEngine

    all_rows = np.array(sorted(cells))
    weights = np.ones(len(rows)) if weights is None else weights
    r = recipe(L(**options))
    index = FrustumIndex.from_cells(int(all_rows.max()) + 1, cells, S)
    got = tag_columns(GridEngine(), index, rows, weights, r, all_rows)
    ref = tag_columns(ReferenceEngine(), reference_state(cells), rows, weights, r, all_rows)
    assert got.keys() == ref.keys() and all(np.array_equal(got[k], ref[k]) for k in got), (got, ref)
    return got


def test_eps_rule_decides_whether_a_one_voxel_gap_joins_two_blocks():
    # two 3x3x3 blocks with one empty voxel layer between them: centres exactly 2 voxels (= eps) apart
    field, rows = vote_field([((0, 0, 0), (2, 2, 2), 4), ((4, 0, 0), (6, 2, 2), 4)])
    le = propose(field, rows, **{**PAPER, "dbscan_eps_rule": "<="})
    lt = propose(field, rows, **{**PAPER, "dbscan_eps_rule": "<"})
    assert len(le["level"]) == 1 and le["n_voxels"][0] == 54
    assert len(lt["level"]) == 2 and sorted(lt["n_voxels"]) == [27, 27]


def test_the_paper_loses_a_ridge_joined_lower_peak_and_peaks_keep_it():
    # a ridge of 2 votes joins a high peak (10 votes, x 0-2) and a lower one (4 votes, x 10-12)
    field, rows = vote_field([((0, 0, 0), (2, 2, 2), 10), ((3, 0, 0), (9, 2, 2), 2), ((10, 0, 0), (12, 2, 2), 4)])
    paper = propose(field, rows, **PAPER)
    # levels 0.75 / 0.5 (>= 8 / 5 votes): the high peak; 0.25 (>= 3): both peaks, the lower one's
    # box contains no higher box and survives; level 0: one box around all, it contains the rest
    assert sorted(np.round(paper["bmin"][:, 0], 6)) == [0.1, 2.1]
    peaks = propose(field, rows, suppression="peaks", peak_min_prominence=0.15)
    assert len(peaks["level"]) == 2
    assert sorted(np.round(peaks["bmin"][:, 0], 6)) == [0.1, 2.1]
    # heights: 10 and 4 votes (the peak's largest vote), levels 1.0 and 0.4 of the maximum
    assert sorted(peaks["votes"].tolist()) == [4, 10] and sorted(peaks["level"].tolist()) == [0.4, 1.0]
    # the lower peak rises 2 votes (0.2 of the maximum) above the ridge: a floor of 0.3 drops it
    one = propose(field, rows, suppression="peaks", peak_min_prominence=0.3)
    assert len(one["level"]) == 1 and one["votes"][0] == 10


def test_peak_extent_sets_the_box_size():
    # a pyramid of stacked blocks (votes add up): 18 votes on the core x = 4, 8 on x = 3 and 5,
    # 2 on the rest of x 0-8
    field, rows = vote_field([((4, 0, 0), (4, 2, 2), 10), ((3, 0, 0), (5, 2, 2), 6), ((0, 0, 0), (8, 2, 2), 2)])
    widths = {}
    for extent in (1.0, 0.4, 0.1):
        r = propose(field, rows, suppression="peaks", peak_extent=extent, dbscan_min_samples=1)
        assert len(r["level"]) == 1 and r["votes"][0] == 18
        widths[extent] = round(float(r["bmax"][0, 0] - r["bmin"][0, 0]) / S)
    # the peak's cluster down to 18 votes (the core, padded to one voxel on its flat axis), to
    # 0.4 x 18 = 7.2 (>= 8 votes: x 3-5, 2 voxels centre to centre), to 1.8 (>= 2: x 0-8)
    assert widths == {1.0: 1, 0.4: 2, 0.1: 8}


def test_explain_suppression_keeps_a_lower_box_its_higher_box_explains_little_of():
    # a big 2-vote slab holding a small block of 12 votes: the slab's box contains the block's
    # (the paper: the slab dies)
    field, rows = vote_field([((0, 0, 0), (9, 9, 0), 2), ((0, 0, 0), (2, 2, 0), 10)])
    paper = propose(field, rows, **PAPER)
    explain = propose(field, rows, **{**PAPER, "suppression": "explain", "explain_ratio": 0.5})
    assert paper["n_voxels"].tolist() == [9]
    assert sorted(explain["n_voxels"].tolist()) == [9, 100]  # 9 of 100 voxels explained: the slab stays
    # the same block holding most of a smaller slab: explained (9 of 12), so it dies as in the paper
    field, rows = vote_field([((0, 0, 0), (3, 2, 0), 2), ((0, 0, 0), (2, 2, 0), 10)])
    assert propose(field, rows, **{**PAPER, "suppression": "explain"})["n_voxels"].tolist() == [9]
    # no suppression: every level's cluster (the block's voxels have 12 votes, the slab's 2:
    # levels 0.75, 0.5, 0.25 need 9, 6, 3 votes: the block; level 0: the slab)
    none = propose(field, rows, **{**PAPER, "suppression": "none"})
    assert sorted(none["n_voxels"].tolist()) == [9, 9, 9, 12]


def test_ratio_score_prefers_voxels_the_untagged_views_did_not_see():
    # views 0-5 see block A, views 0-11 see block B; only views 0-5 have the tag
    field, rows = vote_field([((0, 0, 0), (2, 2, 2), 6), ((6, 0, 0), (8, 2, 2), 12)])
    tagged = rows[:6]
    out = propose(field, tagged, **{**PAPER, "score": "ratio", "ratio_prior": 1.0})
    best = int(np.argmax(out["score"]))
    assert out["bmax"][best, 0] < 1.0  # block A (x < 0.6 m), not B
    # B: seen by all 12 views, 6 tagged = the base rate 0.5: ratio (6 + 0.5) / (12 + 1) = 0.5, lift 0
    assert out["score"][1 - best] == pytest.approx(0.0)
    # A: (6 + 0.5) / (6 + 1), lift (6.5 / 7 - 0.5) / 0.5
    assert out["score"][best] == pytest.approx((6.5 / 7 - 0.5) / 0.5, rel=1e-6)
    votes = propose(field, tagged, **PAPER)
    assert len(set(votes["votes"].tolist())) == 1  # votes alone cannot tell the blocks apart


def test_ratio_score_needs_every_kept_view_and_fills_the_score_column():
    poses = [look_at((0.0, -0.3 * k, 1.5), (0.0, 1.0, 1.5)) for k in range(4)]
    tm = TagMap(table(poses), ["picture"] * 2, ["v0", "v1"])
    t = localize_all(tm, L(score="ratio"))
    assert "score" in t.column_names and t.num_rows >= 1
    # an index of the tagged views only does not serve the ratio: the untagged views are its evidence
    tagged = build_index(tm, L())
    assert tagged.rows.tolist() == [0, 1]
    assert build_index(tm, L(score="ratio"), index=tagged).rows.tolist() == [0, 1, 2, 3]
    assert localize_all(tm, L(score="ratio"), index=tagged).equals(t)
    # nor does an index of other voting options (surface voting, here without grids: the same voxels)
    assert build_index(tm, L(voting="surface"), index=tagged) is not tagged


def test_box_margin_grows_every_box_by_the_margin():
    field, rows = vote_field([((0, 0, 0), (2, 2, 2), 6), ((6, 0, 0), (8, 2, 2), 3)])
    a = propose(field, rows, dbscan_eps_rule="<")
    b = propose(field, rows, dbscan_eps_rule="<", box_margin_m=0.25)
    np.testing.assert_allclose(b["bmin"], a["bmin"] - 0.25)
    np.testing.assert_allclose(b["bmax"], a["bmax"] + 0.25)
    assert b["votes"].tolist() == a["votes"].tolist() and b["n_voxels"].tolist() == a["n_voxels"].tolist()


# --- depth holes ----------------------------------------------------------------------------------
def test_depth_holes_ignored_or_counted():
    d = np.array([[0.0, 0.0, 1.0, 2.0, 3.0, np.nan]])
    ig = depth_statistics(d)
    ct = depth_statistics(d, holes="count")
    assert ig["mean"] == pytest.approx(2.0) and ig["median"] == pytest.approx(2.0)
    assert ct["mean"] == pytest.approx(1.2) and ct["median"] == pytest.approx(1.0)  # zeros in, NaN out
    assert ct["p80"] == pytest.approx(np.percentile([0, 0, 1, 2, 3], 80))
    assert ig["valid_fraction"] == ct["valid_fraction"] == pytest.approx(0.5)


# --- rooms ----------------------------------------------------------------------------------------
def test_room_rules_and_region_tags_are_ram_tags():
    vocab = set((data_dir() / "ram" / "ram_tag_list.txt").read_text(encoding="utf-8").splitlines())
    rules = read_room_rules()
    assert rules and all(0 < r.confidence <= 1 for r in rules)
    assert not {t for r in rules for t in (r.object_tag, r.room_tag)} - vocab
    rooms = room_tag_names(rules)
    assert rooms == {"bedroom", "bathroom", "kitchen", "dining room", "living room", "office"}
    regions = region_tag_names()
    assert rooms <= regions and not regions - vocab
    assert "closet" not in regions  # also furniture
    assert L().region_tag_set() == regions and L(region_tags="none").region_tag_set() == frozenset()
    assert L(region_tags="kitchen, hall").region_tag_set() == {"kitchen", "hall"}


def test_bad_rule_tables_are_refused_with_the_file_named(tmp_path):
    bad = tmp_path / "rules.tsv"
    bad.write_text("object_tag\troom_tag\tconfidence\nbed\tbedroom\t1.5\n")
    with pytest.raises(InputError, match=r"rules.tsv: rule 1 \(bed -> bedroom\): confidence 1.5"):
        read_room_rules(bad)
    with pytest.raises(InputError, match="not found"):
        read_room_rules(tmp_path / "missing.tsv")


def test_inferred_room_rows_and_their_source_round_trip(tmp_path):
    vt = table([look_at((0, 0, 1.5), (1, 0, 1.5)) for _ in range(4)])
    tags = ["bed", "bed", "couch", "toilet bowl", "bathroom", "toilet bowl"]
    vids = ["v0", "v1", "v1", "v2", "v3", "v3"]
    tm = TagMap(vt, tags, vids, [0.3, 0.2, 0.1, 0.4, 0.05, 0.5])
    out = infer_room_tags(tm)
    assert out.viewpoints_for("bedroom") == ["v0", "v1"]
    assert out.viewpoints_for("living room") == ["v1"] and out.viewpoints_for("bathroom") == ["v2", "v3"]
    assert out.tag_sources("bedroom") == {INFERRED} and out.tag_sources("bed") == {None}
    obs = out.observations("bedroom")
    assert obs.rows.tolist() == [0, 1] and obs.confidence[0] == pytest.approx(0.9)  # the rule's prior
    # the tagger's own bathroom row of v3 stays (its confidence, no source); v2's is inferred
    bath = dict(zip(out.viewpoints_for("bathroom"), out.observations("bathroom").confidence, strict=True))
    assert bath["v3"] == pytest.approx(0.05) and bath["v2"] == pytest.approx(0.95)
    assert out.tag_sources("bathroom") == {None, INFERRED}
    # a confidence floor above a rule's confidence switches that rule off
    assert "living room" not in infer_room_tags(tm, min_confidence=0.8)
    artifacts.save_map(tmp_path / "m", out)
    back = artifacts.load_map(tmp_path / "m")
    assert back.tag_sources("bedroom") == {INFERRED} and back.tag_sources("couch") == {None}
    assert back.sources() == out.sources()


def test_region_settings_apply_to_region_tags_only():
    vt = wall_views(with_grid=False)
    ids = [f"v{i}" for i in range(4)]
    tm = TagMap(vt, ["picture"] * 4 + ["kitchen"] * 4, ids + ids)
    objects_only = localize_all(tm, L(score="ratio", region_tags="none")).to_pandas()
    mixed = localize_all(tm, L(score="ratio", region_tags="kitchen")).to_pandas()
    pa_ = objects_only[objects_only.tag == "picture"].reset_index(drop=True)
    pb = mixed[mixed.tag == "picture"].reset_index(drop=True)
    assert pa_.equals(pb)  # the object tag is untouched
    kitchen = mixed[mixed.tag == "kitchen"]
    assert len(kitchen) == 1 and kitchen.score.isna().all()  # region_score votes: one peak, no ratio
    # the region box (half maximum) holds the object box of the same votes (3/4 of its height)
    obj = objects_only[objects_only.tag == "kitchen"].iloc[0]
    room = kitchen.iloc[0]
    for a in "xyz":
        assert room[f"{a}min"] <= obj[f"{a}min"] + 1e-9 and room[f"{a}max"] >= obj[f"{a}max"] - 1e-9
    assert room.n_voxels > obj.n_voxels


# --- options -----------------------------------------------------------------------------------------
def test_new_options_are_validated_with_the_flag_named():
    for kwargs, text in (
        ({"suppression": "explian"}, "--suppression 'explian' is unknown; pass one of peaks, contain"),
        ({"dbscan_eps_rule": "<<"}, "--dbscan-eps-rule '<<' is unknown"),
        ({"peak_extent": 0.0}, "--peak-extent must be a positive number"),
        ({"explain_ratio": 1.5}, "--explain-ratio must be <= 1"),
        ({"box_margin_m": -0.1}, "--box-margin-m must be >= 0"),
        ({"region_tags": " "}, "--region-tags must be rooms, none or a comma-separated list"),
        ({"region_levels": (1.2,)}, "--region-levels must be < 1"),
        ({"voting": "surfaces"}, "--voting 'surfaces' is unknown"),
    ):
        with pytest.raises(InputError, match=text.replace("(", r"\(")):
            L(**kwargs)
    with pytest.raises(InputError, match="--preset 'authors' is unknown; pass one of default, paper"):
        L.preset("authors")


def test_every_new_option_is_significant():
    base = L().hash_dict()
    changed = {
        "dbscan_eps_rule": "<=",
        "suppression": "contain",
        "explain_ratio": 0.3,
        "peak_levels": 12,
        "peak_min_level": 0.1,
        "peak_min_prominence": 0.1,
        "peak_extent": 0.5,
        "region_tags": "none",
        "region_suppression": "contain",
        "region_peak_extent": 0.25,
        "region_levels": (0.25,),
        "region_score": "ratio",
        "score": "ratio",
        "ratio_prior": 3.0,
        "ratio_shrink": "zero",
        "ratio_min_votes": 3,
        "voting": "surface",
        "surface_front_m": 0.3,
        "surface_back_m": 0.6,
        "surface_holes": "skip",
        "surface_far": "plane",
        "box_margin_m": 0.25,
    }
    for name, value in changed.items():
        assert L(**{name: value}).hash_dict() != base, name
    assert "region_tags_sha256" in base and "region_tags_sha256" not in L(region_tags="none").hash_dict()
    from tagmap.stages.options import DepthOptions, ExportOptions

    assert DepthOptions(depth_grid="8x6").hash_dict() != DepthOptions().hash_dict()
    assert DepthOptions(depth_holes="count").hash_dict() != DepthOptions().hash_dict()
    assert ExportOptions(room_inference=False).hash_dict() != ExportOptions().hash_dict()
    assert ExportOptions(room_min_confidence=0.7).hash_dict() != ExportOptions().hash_dict()
    assert "room_rules_sha256" in ExportOptions().hash_dict()
