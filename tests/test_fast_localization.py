"""The grid engine (tagmap.localization.fast) gives the reference engine's answers (issues 12, 19).

The reference (tests/localization_reference.py) is the oracle. Every comparison is exact: the same
frustum voxels, the same DBSCAN labels (numbering included), and ``pyarrow.Table.equals`` on the
proposal tables (ids, votes, levels, boxes, n_voxels, score). Maps: the hand-built cases of
test_localize.py, randomized maps (clustered cameras, tags seen by 1 to all viewpoints, poses on
the voxel lattice and rotated ones, off-centre principal points, mixed near/far, surface grids with
holes), every option (each suppression, score, voting, weighting, top-k, margins, region settings,
other voxel sizes, eps inside the cube, the 33-cell ball, and radii the grid labelling does not
cover), and 7-Scenes' real trajectory.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from sklearn.cluster import DBSCAN
from viewpoint_helpers import viewpoint_table

from tagmap.errors import TagmapError
from tagmap.localization.clustering import grid_dbscan
from tagmap.localization.engine import recipe
from tagmap.localization.fast_clustering import dbscan_grid
from tagmap.localization.index import FrustumIndex
from tagmap.localization.options import LocalizationOptions as LocalizationParams
from tagmap.localization.proposals import build_index, localize_all, localize_tag, map_rows
from tagmap.surface import GridLayout, encode_depth_grid
from tagmap.tag_map import TagMap
from tagmap.viewpoints import ViewpointTable, look_at
from tests.localization_crosscheck import tables_equal
from tests.localization_reference import ReferenceEngine, frustum_voxel_ijk

REFERENCE = ReferenceEngine()


def localize_all_reference(tm, params, tags=None):
    return localize_all(tm, params, tags=tags, engine=REFERENCE)


def localize_tag_reference(tm, tag, params):
    return localize_tag(tm, tag, params, engine=REFERENCE)


def random_table(rng, n: int, spread: float = 4.0, lattice: bool = False) -> ViewpointTable:
    """``n`` cameras around a few centres; ``lattice``: axis-aligned poses at voxel-grid positions
    (the cases where a cell centre lies exactly on a frustum face)."""
    poses = []
    for _ in range(n):
        if lattice:
            T = np.eye(4)
            perm = rng.permutation(3)
            sign = rng.choice([-1.0, 1.0], 3)
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = sign
            if np.linalg.det(R) < 0:
                R[:, 0] *= -1
            T[:3, :3] = R
            T[:3, 3] = rng.integers(-10, 10, 3) * 0.1
            poses.append(T)
        else:
            c = rng.normal(0, spread / 3, 3)
            poses.append(look_at(c, rng.normal(0, 1, 3) + [0, 0, 0.01], up=(0, 0, 1)))
    w = rng.choice([64, 100, 160], n)
    h = rng.choice([48, 100, 120], n)
    f = rng.uniform(60, 220, n)
    cx = np.where(rng.random(n) < 0.5, w / 2, rng.uniform(0, 1, n) * w)
    cy = np.where(rng.random(n) < 0.5, h / 2, rng.uniform(0, 1, n) * h)
    far = rng.choice([1.0, 2.0, 2.5, 3.0, np.nan], n)
    near = rng.choice([0.2, 0.2, 0.5, np.nan], n)
    return ViewpointTable(
        viewpoint_id=[f"v{i}" for i in range(n)],
        image_path=[f"img{i}.png" for i in range(n)],
        T_world_cam=np.stack(poses),
        fx=f,
        fy=f * rng.uniform(0.8, 1.2, n),
        cx=cx,
        cy=cy,
        width=w,
        height=h,
        near_m=near,
        far_m=far,
        depth_mean_m=np.full(n, 1.0),
        depth_median_m=np.full(n, 1.0),
        depth_p80_m=np.full(n, 2.0),
        kept=rng.random(n) < 0.9,
        filter_reason=[None] * n,
    )


def random_map(rng, n_views: int, n_tags: int, lattice: bool = False, grids: bool = False) -> TagMap:
    vt = random_table(rng, n_views, lattice=lattice)
    if grids:
        vt.depth_grid[:] = random_grids(rng, n_views)
    tags = {}
    for t in range(n_tags):
        k = int(rng.choice([1, 2, 3, 5, 8, n_views]))
        views = rng.choice(n_views, size=min(k, n_views), replace=False)
        tags[f"t{t}"] = {f"v{v}": (None if rng.random() < 0.2 else float(rng.uniform(0, 1))) for v in views}
    return TagMap.from_dict(vt, tags)


def random_grids(rng, n: int) -> list:
    """Surface grids of random depth images (0.4-3.5 m, scattered holes, some half-empty frames,
    two layouts), and no grid for some viewpoints."""
    grids = []
    for i in range(n):
        if rng.random() < 0.15:
            grids.append(None)
            continue
        d = rng.uniform(0.4, 3.5, (24, 32)) * (1 + 0.5 * np.sin(np.arange(32) / 5.0))[None, :]
        d[rng.random((24, 32)) < 0.1] = 0.0
        if rng.random() < 0.2:
            d[:, :10] = 0.0
        grids.append(encode_depth_grid(d, GridLayout(8, 6, (0, 100)) if i % 3 else GridLayout()))
    return grids


PAPER = LocalizationParams.preset("paper")
PARAMS = [
    # the paper's algorithm (the preset), every parameter path
    PAPER.replace(far_cap_m=3.0),
    PAPER.replace(far_cap_m=3.0, weight_by_confidence=True),
    PAPER.replace(far_cap_m=3.0, top_k=3),
    PAPER.replace(far_cap_m=3.0, levels=(0.0, 0.3, 0.6, 0.9), dbscan_min_samples=3),
    PAPER.replace(far_cap_m=2.5, voxel_size_m=0.15, dbscan_eps_m=0.3),  # eps = 2 cells
    PAPER.replace(far_cap_m=3.0, dbscan_eps_m=0.3),  # 1.5 cells: 18-neighbourhood
    PAPER.replace(far_cap_m=3.0, dbscan_eps_m=0.2),  # 1 cell: 6-neighbourhood
    PAPER.replace(far_cap_m=2.0, dbscan_eps_m=0.5),  # 2.5 cells: the reference DBSCAN fallback
    PAPER.replace(far_cap_m=3.0, dbscan_min_samples=1),
    # issue 13's defaults (peaks, eps rule "<", region tags) and the other suppressions / margins
    LocalizationParams(far_cap_m=3.0),
    LocalizationParams(far_cap_m=3.0, weight_by_confidence=True),
    LocalizationParams(far_cap_m=3.0, dbscan_eps_rule="<=", peak_levels=5, box_margin_m=0.1),
    LocalizationParams(far_cap_m=3.0, region_tags="t1,t2,t3", region_suppression="contain"),
    LocalizationParams(far_cap_m=3.0, suppression="explain"),
    LocalizationParams(far_cap_m=3.0, suppression="none", dbscan_eps_m=0.3, top_k=4),
    LocalizationParams(far_cap_m=3.0, suppression="contain", dbscan_eps_m=0.2),  # "<" 1 cell: fallback
    # the ratio score and surface-aware voting (the reference's only until issue 19)
    LocalizationParams(far_cap_m=3.0, score="ratio"),
    LocalizationParams(far_cap_m=3.0, voting="surface"),
    PAPER.replace(far_cap_m=3.0, score="ratio", voting="surface", weight_by_confidence=True),
]


# --- frusta ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("lattice", [False, True])
def test_frustum_index_equals_reference_voxels(lattice):
    rng = np.random.default_rng(3 + lattice)
    vt = random_table(rng, 300, lattice=lattice)
    for params in (LocalizationParams(far_cap_m=3.0), LocalizationParams(voxel_size_m=0.1, far_cap_m=2.0)):
        rows = np.arange(len(vt))
        index = FrustumIndex.build(vt, rows, params.voxel_voting)
        near = np.where(np.isfinite(vt.near_m) & (vt.near_m >= 0), vt.near_m.astype(np.float64), 0.2)
        far = np.where(
            np.isfinite(vt.far_m), np.minimum(vt.far_m.astype(np.float64), params.far_cap_m), params.far_cap_m
        )
        n_cells = 0
        for p, r in enumerate(rows):
            ref = frustum_voxel_ijk(vt, r, near[r], far[r], params.voxel_size_m)
            got = index.ijk_of(index.lin[index.offsets[p] : index.offsets[p + 1]])
            np.testing.assert_array_equal(got, ref)  # same voxels, same (i, j, k) order
            n_cells += len(ref)
        assert n_cells > 10_000


def test_frustum_index_marks_oversize_and_raises_like_the_reference():
    poses = [look_at([0, 0, 0], [1, 0, 0]), look_at([0, 0, 0], [0, 1, 0])]
    vt = viewpoint_table(poses, fx=100.0, far=[100.0, 3.0], depth_p80=1.0, ids=["a", "b"], image_path="{i}.png")
    tm = TagMap.from_dict(vt, {"sky": ["a"], "mug": ["b"]})
    params = LocalizationParams(far_cap_m=100.0, max_frustum_voxels=100_000)
    with pytest.raises(TagmapError) as ref:
        localize_all_reference(tm, params)
    with pytest.raises(TagmapError) as grid:
        localize_all(tm, params)
    assert str(grid.value) == str(ref.value)
    # a map-wide index does not raise; only a query that uses the big frustum does
    index = build_index(tm, params)
    assert localize_tag(tm, "mug", params, index=index).equals(localize_tag_reference(tm, "mug", params))
    with pytest.raises(TagmapError, match="max_frustum_voxels"):
        localize_tag(tm, "sky", params, index=index)


# --- DBSCAN ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(3))
def test_dbscan_grid_equals_sklearn_and_grid_dbscan(seed):
    rng = np.random.default_rng(seed)
    checked = 0
    for _ in range(60):
        ext = int(rng.integers(3, 14))
        density = rng.uniform(0.03, 0.7)
        occ = rng.random((ext, ext, int(rng.integers(2, 14)))) < density
        # 2.5 and 0.9 cells: no grid labelling of their own (clustering.grid_dbscan per slab)
        eps = float(rng.choice([0.9, 1.0, 1.5, 1.8, 2.0, 2.1, 2.5]))
        ms = int(rng.integers(1, 12))
        r = max(1, int(np.floor(eps * (1 + 1e-9))))
        padded = np.zeros(tuple(d + 2 * r for d in occ.shape), dtype=bool)
        padded[r:-r, r:-r, r:-r] = occ
        labels, n = dbscan_grid(padded, eps, ms)
        pts = np.argwhere(padded)  # (i, j, k) order
        if len(pts) == 0:
            assert n == 0
            continue
        ref = DBSCAN(eps=eps, min_samples=ms).fit(pts.astype(float)).labels_
        np.testing.assert_array_equal(labels[tuple(pts.T)] - 1, ref)
        np.testing.assert_array_equal(labels[tuple(pts.T)] - 1, grid_dbscan(pts, eps, ms))
        assert n == ref.max() + 1
        assert not labels[~padded].any()
        checked += 1
    assert checked > 40


def test_dbscan_grid_bridges_join_cells_two_apart():
    # two core blobs two cells apart along x with an empty plane between them: one cluster at eps = 2
    occ = np.zeros((12, 7, 7), dtype=bool)
    occ[2:5, 2:5, 2:5] = True
    occ[6:9, 2:5, 2:5] = True  # x = 4 and x = 6 are two apart; x = 5 is empty
    labels, n = dbscan_grid(occ, 2.0, 5)
    assert n == 1 and labels[occ].min() == 1
    labels, n = dbscan_grid(occ, 1.9, 5)  # the cube only: two clusters, numbered in (i, j, k) order
    assert n == 2 and labels[3, 3, 3] == 1 and labels[7, 3, 3] == 2


@pytest.mark.parametrize("eps", [1.5, 2.0 * (1 - 1e-6), 2.0])
def test_dbscan_grid_on_a_stack_of_slabs_equals_each_slab_alone(eps):
    # a 4D stack clusters every slab on its own, numbered slab after slab
    rng = np.random.default_rng(7)
    slabs = np.zeros((5, 12, 10, 9), dtype=bool)
    slabs[:, 2:-2, 2:-2, 2:-2] = rng.random((5, 8, 6, 5)) < np.array([0.05, 0.3, 0.5, 0.7, 0.0])[:, None, None, None]
    labels, n = dbscan_grid(slabs, eps, 4)
    offset = 0
    for j in range(len(slabs)):
        alone, n_j = dbscan_grid(np.ascontiguousarray(slabs[j]), eps, 4)
        assert np.array_equal(labels[j], np.where(alone > 0, alone + offset, 0))
        offset += n_j
    assert n == offset and offset > 2


# --- whole localization ------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("lattice", [False, True])
def test_random_maps_give_identical_tables(seed, lattice):
    rng = np.random.default_rng(100 + seed)
    tm = random_map(rng, 40, 25, lattice=lattice)
    rows_found = 0
    for params in PARAMS:
        ref = localize_all_reference(tm, params)
        grid = localize_all(tm, params)
        assert grid.equals(ref), params
        rows_found += ref.num_rows
    assert rows_found > 50


def test_hand_built_cases_identical():
    cam = [look_at([0, 0, 0], [1, 0, 0]), look_at([2, -2, 0], [0, 1, 0]), look_at([50, 50, 0], [1, 0, 0])]
    vt = viewpoint_table(cam, cx=[50.0, 0.0, 50.0], image_path=["a", "b", "c"])
    tm = TagMap.from_dict(vt, {"mug": {"v0": 0.9, "v1": 0.5, "v2": 0.2}, "lamp": ["v1"], "door": ["v2"]})
    for params in PARAMS:
        assert localize_all(tm, params).equals(localize_all_reference(tm, params))


def test_single_tag_with_a_shared_index_and_workers():
    rng = np.random.default_rng(9)
    tm = random_map(rng, 60, 80)
    params = LocalizationParams(far_cap_m=3.0)
    index = build_index(tm, params)
    assert build_index(tm, params, index=index) is index
    ref = localize_all_reference(tm, params)
    for tag in tm.unique_tags()[:20]:
        assert localize_tag(tm, tag, params, index=index).equals(localize_tag_reference(tm, tag, params))
    # an index serves only the parameters it was built for; another voxel size rebuilds
    other = LocalizationParams(far_cap_m=3.0, voxel_size_m=0.25)
    tag = tm.unique_tags()[0]
    assert localize_tag(tm, tag, other, index=index).equals(localize_tag_reference(tm, tag, other))
    assert build_index(tm, other, index=index) is not index
    # the ratio score needs every kept viewpoint, tagged or not: the tagged views' index does not serve it
    few = TagMap.from_dict(tm.viewpoints, {t: tm.viewpoints_for(t) for t in tm.unique_tags()[:4]})
    ratio = params.replace(score="ratio")
    assert len(map_rows(few, ratio)) == int(tm.viewpoints.kept.sum()) > len(map_rows(few, params))
    tagged = build_index(few, params)
    assert build_index(few, ratio, index=tagged) is not tagged
    assert localize_tag(few, tag, ratio, index=tagged).equals(localize_tag_reference(few, tag, ratio))
    # two forked workers give the same table (80 tags: above the one-process cut-off)
    assert localize_all(tm, params, index=index, workers=2).equals(ref)


def test_sevenscenes_trajectory_identical(sevenscenes):
    from PIL import Image

    from tests.test_localize_7scenes import CX, CY, FX, FY, NEAR, H, W, sample_points, seeing_viewpoints

    frames = sevenscenes / "frames"
    ids = sorted(p.name[: len("frame-000000")] for p in frames.glob("frame-*.pose.txt"))[::2]
    T = np.stack([np.loadtxt(frames / f"{i}.pose.txt") for i in ids])
    depth = np.stack([np.asarray(Image.open(frames / f"{i}.depth.png"), dtype=np.float32) / 1000.0 for i in ids])
    depth[depth >= 65.0] = 0.0
    far = np.array([np.percentile(d[d > 0], 80) for d in depth])
    vt = viewpoint_table(
        T, fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H, near=NEAR, far=far, ids=ids,
        image_path=[f"{i}.color.jpg" for i in ids],
    )  # fmt: skip
    points = sample_points(vt, depth, 30)
    sees = seeing_viewpoints(vt, depth, points)
    views, pts = np.nonzero(sees)
    tm = TagMap(vt, [f"point{p:02d}" for p in pts], vt.viewpoint_id[views])
    for params in (
        PAPER,
        PAPER.replace(weight_by_confidence=True),
        LocalizationParams(),
        LocalizationParams(score="ratio"),
    ):
        ref = localize_all_reference(tm, params)
        assert ref.num_rows >= 30
        assert localize_all(tm, params).equals(ref)


def test_localize_all_cli_imports_no_torch_and_matches_the_reference(tmp_path):
    """`tagmap localize MAP --all` (2 workers) writes the reference's table and never imports torch,
    open3d, sklearn or pandas (the whole-process time of issue 12 counts every import)."""
    import subprocess
    import sys

    from tagmap.mapdir import artifacts

    rng = np.random.default_rng(5)
    tm = random_map(rng, 50, 70)
    artifacts.save_map(tmp_path, tm)
    code = (
        "import sys; from tagmap.cli import main; rc = main(['localize', sys.argv[1], '--all', '--far-cap', '3', "
        "'--workers', '2']); "
        "heavy = [m for m in ('torch', 'open3d', 'sklearn', 'pandas', 'luigi') if m in sys.modules]; "
        "print(heavy); sys.exit(rc)"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    ref = localize_all_reference(tm, LocalizationParams(far_cap_m=3.0))
    assert artifacts.read_proposals(tmp_path / artifacts.PROPOSALS_FILE).equals(ref)


def test_core_localization_tests_give_the_reference_tables(tmp_path):
    """The core tests (test_localize.py) and the real-geometry test (test_localize_7scenes.py) run
    with every localize_all / localize_tag call computed both ways: the fast table must equal the
    reference's (or both raise the same message). tests/localization_crosscheck.py does the check."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    record = tmp_path / "crosscheck.json"
    env = dict(os.environ, TAGMAP_CROSSCHECK_RECORD=str(record))
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "tests.localization_crosscheck"]
    cmd += [
        "tests/test_localize.py",
        "tests/test_localize_7scenes.py",
        "tests/test_paper_preset.py",
        "tests/test_fidelity.py",
    ]
    out = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    counts = json.loads(record.read_text())
    assert counts["compared"] >= 20 and counts["rows"] >= 100, counts


def test_arrow_array_equals_pa_array():
    import pyarrow as pa

    from tagmap.mapdir.artifacts import arrow_array

    rng = np.random.default_rng(0)
    for a in (rng.normal(size=7), np.array([1.5, np.nan, -0.0]), rng.integers(0, 9, 5).astype(np.int32)):
        for x in (a, a[::2], a.astype(np.float32)):
            got, ref = arrow_array(x), pa.array(x)
            assert got.type == ref.type and got.null_count == ref.null_count == 0
            np.testing.assert_array_equal(got.to_numpy(), ref.to_numpy())  # NaN == NaN here, bits of -0.0 too
            assert got.to_numpy().tobytes() == ref.to_numpy().tobytes()
    for strings in (["fridge#0", "café", ""], []):
        assert arrow_array(strings).equals(pa.array(strings, pa.string()))


def test_tools_keep_one_frustum_index_and_answer_as_the_reference(tmp_path):
    from tagmap.mapdir import artifacts
    from tagmap.tools import TagMapTools

    rng = np.random.default_rng(11)
    tm = random_map(rng, 40, 30)
    artifacts.save_map(tmp_path, tm)
    params = LocalizationParams(far_cap_m=3.0)
    tools = TagMapTools.open(tmp_path, params)
    index = tools._frustum_index
    assert index is not None  # built at load: the map has no proposals.parquet
    for tag in tm.unique_tags()[:10]:
        assert tools._proposals_of(tag) == localize_tag_reference(tm, tag, params).to_pylist()
    assert tools.frustum_index is index  # reused, not rebuilt


# every option: the grid engine and the reference give the same tables -------------------------------------
MODES = list(
    itertools.product(
        ("peaks", "contain", "explain", "none"), ("votes", "ratio"), ("frustum", "surface"), (False, True)
    )
)
EXTRA = [
    {"top_k": 3, "score": "ratio", "weight_by_confidence": True},
    {"box_margin_m": 0.1, "suppression": "contain"},
    {"suppression": "explain", "explain_ratio": 0.3},
    {"score": "ratio", "ratio_prior": 3.0, "ratio_shrink": "zero", "ratio_min_votes": 3},
    {"voting": "surface", "surface_front_m": 0.4, "surface_back_m": 0.1, "surface_holes": "skip"},
    {"voting": "surface", "surface_far": "plane", "score": "ratio"},
    {"voting": "surface", "dbscan_eps_m": 0.5},  # 2.5 cells: no grid labelling of its own
    {"score": "ratio", "dbscan_eps_m": 0.5, "suppression": "contain"},
    {"region_suppression": "explain", "region_levels": (0.25, 0.5), "region_score": "ratio"},
    {"region_peak_extent": 0.25, "voting": "surface"},
    {"peak_levels": 5, "peak_min_level": 0.6, "score": "ratio"},
    {"peak_min_prominence": 0.05, "peak_extent": 0.3, "weight_by_confidence": True},
    {"levels": (0.0, 0.3, 0.6, 0.9), "dbscan_min_samples": 3, "suppression": "contain", "voting": "surface"},
    {"voxel_size_m": 0.15, "dbscan_eps_m": 0.3, "score": "ratio"},
    {"dbscan_eps_rule": "<=", "voting": "surface", "weight_by_confidence": True},
]


@pytest.mark.parametrize("mode", MODES, ids=lambda m: "-".join(map(str, m)))
def test_every_mode_gives_the_reference_tables(mode):
    """Each suppression x score x voting x weighting, with region tags, on a map with surface grids."""
    suppression, score, voting, weighted = mode
    rng = np.random.default_rng(300)
    tm = random_map(rng, 36, 18, grids=True)
    params = LocalizationParams(
        far_cap_m=3.0,
        region_tags="t1,t2,t3",
        suppression=suppression,
        score=score,
        voting=voting,
        weight_by_confidence=weighted,
    )
    ref = localize_all_reference(tm, params)
    assert ref.num_rows >= 18
    assert tables_equal(localize_all(tm, params), ref), params
    tag = tm.unique_tags()[2]
    assert tables_equal(
        localize_tag(tm, tag, params, index=build_index(tm, params)), localize_tag_reference(tm, tag, params)
    )


@pytest.mark.parametrize("extra", EXTRA, ids=lambda e: ",".join(f"{k}={v}" for k, v in e.items()))
def test_every_option_gives_the_reference_tables(extra):
    rng = np.random.default_rng(301)
    tm = random_map(rng, 36, 18, lattice=bool(len(extra) % 2), grids=True)
    params = LocalizationParams(far_cap_m=3.0, region_tags="t1,t2,t3", **extra)
    ref = localize_all_reference(tm, params)
    assert ref.num_rows >= 10
    assert tables_equal(localize_all(tm, params), ref), params


def test_zero_confidences_give_the_reference_peaks():
    # every weight 0: the weighted vote field is flat (the peak tree keeps each cluster at level NaN)
    rng = np.random.default_rng(302)
    tm = random_map(rng, 30, 10)
    tags, vids, _ = tm.pairs()
    zero = TagMap(tm.viewpoints, tags, vids, np.zeros(len(tags)))
    for params in (
        LocalizationParams(far_cap_m=3.0, weight_by_confidence=True),
        PAPER.replace(weight_by_confidence=True),
    ):
        ref = localize_all_reference(zero, params)
        assert ref.num_rows >= 10
        assert tables_equal(localize_all(zero, params), ref)
    assert np.isnan(
        localize_all(zero, LocalizationParams(far_cap_m=3.0, weight_by_confidence=True)).column("level").to_numpy()
    ).all()


def test_weighting_refuses_confidences_that_are_not_probabilities():
    rng = np.random.default_rng(304)
    tm = random_map(rng, 12, 3)
    tags, vids, conf = tm.pairs()
    bad = TagMap(tm.viewpoints, tags, vids, np.where(np.arange(len(tags)) == 0, np.inf, np.nan_to_num(conf)))
    with pytest.raises(TagmapError, match=r"tag 't0': a confidence is not a probability; weight_by_confidence"):
        localize_all(bad, LocalizationParams(far_cap_m=3.0, weight_by_confidence=True))
    assert localize_all(bad, LocalizationParams(far_cap_m=3.0)).num_rows > 0  # unweighted votes ignore it


def test_surface_voting_keeps_fewer_voxels_and_rebuilds_the_index():
    rng = np.random.default_rng(303)
    tm = random_map(rng, 30, 10, grids=True)
    frustum = build_index(tm, LocalizationParams(far_cap_m=3.0))
    surface = LocalizationParams(far_cap_m=3.0, voting="surface", surface_far="plane")
    assert not frustum.matches(surface.voxel_voting)
    banded = build_index(tm, surface, index=frustum)
    assert banded is not frustum and 0 < len(banded.lin) < len(frustum.lin)
    # a viewpoint without a grid votes its whole frustum
    no_grid = [p for p, r in enumerate(banded.rows) if tm.viewpoints.depth_grid[r] is None]
    assert no_grid
    for p in no_grid:
        seg = slice(banded.offsets[p], banded.offsets[p + 1])
        whole = slice(frustum.offsets[p], frustum.offsets[p + 1])
        np.testing.assert_array_equal(banded.lin[seg], frustum.lin[whole])


def test_float_columns_with_nulls_read_from_buffers_as_to_numpy_reads_them():
    import pyarrow as pa

    from tagmap.mapdir.artifact_checks import _float64

    cases = (
        pa.chunked_array([pa.array([0.5, None, 1.0], pa.float32()), pa.array([None, 0.25], pa.float32())]),
        pa.array([0.1, 0.2, None, 0.4, None, 0.6, 0.7, 0.8, None, 1.0], pa.float64()).slice(1),
        pa.array([0.3, 0.9], pa.float32()),
        pa.array([], pa.float32()),
    )
    for a in cases:
        ref = np.asarray(a.to_numpy(zero_copy_only=False), dtype=np.float64)
        np.testing.assert_array_equal(_float64(a), ref)  # NaN where null, the same values elsewhere


# --- peaks on the grid (suppression="peaks") ------------------------------------------------------------------
PEAK_PARAMS = [
    LocalizationParams(),  # issue 13's defaults: the 27-cell cube, 24 cuts
    LocalizationParams(dbscan_eps_rule="<="),  # the 33-cell ball (bridge cells)
    LocalizationParams(dbscan_eps_m=0.3),  # 1.5 cells: 19-cell neighbourhood
    LocalizationParams(peak_min_level=0.0, peak_min_prominence=0.0, peak_extent=0.2),  # every leaf, big boxes
    LocalizationParams(peak_min_level=0.6, peak_min_prominence=0.05, peak_extent=1.0),
    # boxes reach below the lowest cut the peaks' heights need: the grid path clusters lower cuts
    LocalizationParams(peak_min_level=0.5, peak_min_prominence=0.0, peak_extent=0.3),
    LocalizationParams(peak_min_level=1.0, peak_levels=2),  # nothing reaches it but the top: the fallback
    LocalizationParams(peak_levels=256, dbscan_min_samples=1),
    LocalizationParams(peak_levels=5, dbscan_min_samples=9, peak_min_prominence=0.1),
    LocalizationParams(weight_by_confidence=True),
    LocalizationParams(weight_by_confidence=True, peak_min_level=0.1, peak_min_prominence=0.05, peak_extent=0.5),
]


def _vote_grid(counts, weights, params):
    """A VoteGrid of inner ``counts`` (and weights) padded by the DBSCAN radius of ``params``."""
    from tagmap.localization.fast import VoteGrid

    r = int(np.floor(recipe(params).eps_cells * (1 + 1e-9)))
    c = np.pad(np.asarray(counts, dtype=np.int64), r)
    w = None if weights is None else np.pad(np.where(counts > 0, weights, 0.0), r)
    return VoteGrid(np.array([-3, 5, 2], dtype=np.int64) - r, c, w if params.weight_by_confidence else None, r)


def _peaks_both_ways(vg, params):
    """(the grid engine's peak candidates, the reference's peak tree with the reference DBSCAN)."""
    from tagmap.localization.fast_peaks import peak_candidates
    from tests.localization_reference import Votes, peak_proposals

    occ = vg.counts > 0
    counts = vg.counts[occ]
    w = vg.value[occ] if vg.value is not None else None
    v = Votes(np.arange(len(counts)), counts, w, [], np.zeros((0, len(counts)), bool), np.zeros(0, np.int64))
    r = recipe(params)
    s = params.voxel_size_m
    ref = peak_proposals(v, np.argwhere(occ) + vg.origin, params.peaks, r.eps_cells, r.min_samples, s)
    got = peak_candidates(vg, params.peaks, r.eps_cells, r.min_samples, s)
    return got, ref


def _assert_same_candidates(got, ref):
    assert (got is None) == (ref is None)
    if ref is None:
        return
    for a, b in zip(got, ref):
        if b is None:
            assert a is None
        else:
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), (got, ref)


def _bumps(rng, shape, n_bumps, noise):
    """Integer vote counts: a few Gaussian bumps of random heights and widths plus scattered votes."""
    g = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).astype(float)
    f = np.zeros(shape)
    for _ in range(n_bumps):
        c = rng.uniform(0, np.array(shape) - 1)
        f += rng.uniform(3, 40) * np.exp(-((g - c) ** 2).sum(-1) / (2 * rng.uniform(0.8, 3.0) ** 2))
    counts = np.floor(f).astype(np.int64)
    extra = rng.random(shape) < noise
    counts[extra] += rng.integers(1, 4, size=int(extra.sum()))
    return counts


@pytest.mark.parametrize("seed", range(12))
def test_peaks_on_the_grid_equal_the_reference_peak_tree(seed):
    rng = np.random.default_rng(500 + seed)
    shape = tuple(int(x) for x in rng.integers(6, 16, size=3))
    counts = _bumps(rng, shape, int(rng.integers(1, 6)), float(rng.uniform(0, 0.2)))
    if counts.max() == 0:
        counts[0, 0, 0] = 1
    weights = np.round(rng.uniform(0.2, 3.0, size=shape) * counts, 3)
    for params in PEAK_PARAMS:
        _assert_same_candidates(*_peaks_both_ways(_vote_grid(counts, weights, params), params))


def test_peaks_edge_cases_equal_the_reference():
    cases = {}
    one = np.zeros((1, 1, 1), dtype=np.int64)
    one[0, 0, 0] = 1
    cases["single voxel"] = one
    cases["single voxel, many votes"] = one * 40
    # two equal, separate plateaus: ties in height and value (the first in raster order wins ties)
    twin = np.zeros((9, 4, 4), dtype=np.int64)
    twin[0:3, :, :] = 7
    twin[6:9, :, :] = 7
    cases["twins"] = twin
    # the same twins joined by a low ridge: they merge at the bottom cut
    ridge = twin.copy()
    ridge[3:6, 1:3, 1:3] = 1
    cases["twins on a ridge"] = ridge
    # a high peak and a low one (0.3 of the maximum) joined by a valley at 1 vote: the low peak's
    # prominence is decided only at the lowest cuts (the grid path has to reach down to them)
    valley = np.zeros((16, 5, 5), dtype=np.int64)
    valley[0:5, :, :] = 40
    valley[11:16, :, :] = 12
    valley[5:11, 1:4, 1:4] = 1
    cases["low peak over a valley"] = valley
    # 25 distinct counts on 24 cuts: ceil(linspace) repeats a threshold (cut once, np.unique)
    ramp = np.repeat(np.arange(1, 26)[:, None, None], 3, axis=1).repeat(3, axis=2)
    cases["duplicate thresholds"] = ramp
    # votes below min_samples everywhere: no cluster at any cut
    cases["no cluster"] = np.eye(5, dtype=np.int64)[:, :, None] * 3
    for name, counts in cases.items():
        weights = counts * 0.5
        for params in PEAK_PARAMS:
            got, ref = _peaks_both_ways(_vote_grid(counts, weights, params), params)
            _assert_same_candidates(got, ref)
        if name == "low peak over a valley":
            assert ref is not None and len(ref[0]) == 2  # both peaks kept under the defaults


def test_peak_parents_by_sorting_equal_those_by_bincount(monkeypatch):
    # many nodes: parents from the sorted (node, node) pairs, the same rule (most voxels, lowest label)
    from tagmap.localization import fast_peaks

    monkeypatch.setattr(fast_peaks, "_PARENT_BINCOUNT_MAX", 0)
    for seed in range(4):
        rng = np.random.default_rng(900 + seed)
        counts = _bumps(rng, (14, 12, 9), 5, 0.15)
        for params in PEAK_PARAMS:
            _assert_same_candidates(*_peaks_both_ways(_vote_grid(counts, counts * 0.7, params), params))


def test_peaks_on_the_grid_cover_radii_without_a_grid_labelling():
    # 2.5 and 0.9 cells: dbscan_grid labels through clustering.grid_dbscan, the same peaks
    rng = np.random.default_rng(950)
    counts = _bumps(rng, (12, 10, 8), 3, 0.1)
    for eps, ms in ((0.5, 5), (0.18, 1)):
        base = LocalizationParams(dbscan_eps_m=eps, dbscan_min_samples=ms)
        for params in (base, base.replace(weight_by_confidence=True)):
            got, ref = _peaks_both_ways(_vote_grid(counts, counts * 0.3, params), params)
            assert ref is not None
            _assert_same_candidates(got, ref)
