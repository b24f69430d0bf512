"""`tagmap tags | localize | info` on a small map directory, including one written by another tool."""

from __future__ import annotations

import json

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from viewpoint_helpers import viewpoint_table

from tagmap.cli import main
from tagmap.localization import LocalizationOptions, localize_all
from tagmap.mapdir import artifacts
from tagmap.tag_map import TagMap
from tagmap.viewpoints import look_at

POSES = [
    look_at([0, 0, 0], [1, 0, 0]),
    look_at([2, -2, 0], [0, 1, 0]),
    look_at([50, 50, 0], [1, 0, 0]),
    look_at([1, 1, 0], [0, 1, 0]),
]


def small_map(kept=(True, True, True, False)) -> TagMap:
    reasons = [None if k else "mean depth 0.10 m < 0.6 m" for k in kept]
    vt = viewpoint_table(POSES, image_path="images/{i}.png", kept=kept, filter_reason=reasons)
    return TagMap.from_dict(vt, {"mug": {"v0": 0.9, "v1": 0.8, "v2": 0.4}, "sofa": ["v2", "v3"], "lamp": ["v1"]})


@pytest.fixture
def map_dir(tmp_path):
    d = tmp_path / "map"
    artifacts.save_map(d, small_map(), artifacts.build_manifest())
    return d


def test_tags(map_dir, capsys):
    assert main(["tags", str(map_dir)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split() for line in lines] == [["3", "mug"], ["1", "lamp"], ["1", "sofa"]]
    assert main(["tags", str(map_dir), "--json", "--include-dropped"]) == 0
    assert json.loads(capsys.readouterr().out) == {"mug": 3, "sofa": 2, "lamp": 1}


def test_localize_tag_json_and_text(map_dir, capsys):
    assert main(["localize", str(map_dir), "mug", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    ref = localize_all(small_map(), tags=["mug"]).to_pylist()
    assert rows == ref
    assert [r["proposal_id"] for r in rows] == ["mug#0", "mug#1"]
    assert rows[0]["votes"] >= rows[1]["votes"]
    assert set(rows[0]) == {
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
    }
    assert main(["localize", str(map_dir), "mug"]) == 0
    out = capsys.readouterr().out
    assert "mug#0" in out and "mug#1" in out
    # a localization flag needs --recompute (the published proposals are read as they are)
    assert main(["localize", str(map_dir), "mug", "--json", "--levels", "0"]) == 2
    assert "add --recompute" in capsys.readouterr().err
    # with --recompute the flag reaches the parameters: one level only (levels are the paper's
    # containment suppression, hence the preset; a flag beside it wins)
    assert main(["localize", str(map_dir), "mug", "--json", "--recompute", "--preset", "paper", "--levels", "0"]) == 0
    assert {r["level"] for r in json.loads(capsys.readouterr().out)} == {0.0}
    assert main(["localize", str(map_dir), "mug", "--json", "--relocalize", "--weight-by-confidence"]) == 0
    assert "score" in json.loads(capsys.readouterr().out)[0]


def test_localize_preset_and_explicit_flags(map_dir, capsys):
    from tagmap.cli import build_parser
    from tagmap.cli.localize import recompute_params

    def params(*flags):
        args = build_parser().parse_args(["localize", str(map_dir), "mug", "--recompute", *flags])
        return recompute_params(args, map_dir, allowed=True)

    assert params() == LocalizationOptions()
    assert params("--preset", "paper") == LocalizationOptions.preset("paper")
    # a flag given beside the preset wins, even when it names the class default
    explicit = params("--preset", "paper", "--dbscan-eps-rule", "<", "--voxel-size-m", "0.2")
    assert explicit == LocalizationOptions.preset("paper", dbscan_eps_rule="<")
    # a preset without --recompute is refused: the published proposals are read as they are
    assert main(["localize", str(map_dir), "mug", "--json", "--preset", "paper"]) == 2
    assert "--preset" in capsys.readouterr().err
    assert main(["localize", str(map_dir), "mug", "--json", "--recompute", "--preset", "paper"]) == 0
    paper = localize_all(small_map(), LocalizationOptions.preset("paper"), tags=["mug"]).to_pylist()
    assert json.loads(capsys.readouterr().out) == paper


def test_localize_all_writes_proposals_atomically(map_dir, capsys):
    assert main(["localize", str(map_dir), "--all", "--voxel-size", "0.25"]) == 0
    path = map_dir / "proposals.parquet"
    assert path.exists() and not list(map_dir.glob(".*.tmp*"))
    rows = duckdb.sql(f"SELECT tag, proposal_id, votes FROM '{path}' ORDER BY tag, proposal_id").fetchall()
    ref = localize_all(small_map(), LocalizationOptions(voxel_size_m=0.25))
    assert [r[1] for r in rows] == sorted(ref.column("proposal_id").to_pylist())
    assert {r[0] for r in rows} == {"mug", "lamp", "sofa"}
    assert pq.read_schema(path).metadata[b"tagmap"]
    manifest = json.loads((map_dir / "manifest.json").read_text())
    assert manifest["parameters"]["proposals"]["voxel_size_m"] == 0.25
    assert "wrote" in capsys.readouterr().err


def test_errors_exit_2_with_one_line(map_dir, capsys):
    assert main(["localize", str(map_dir), "muggg"]) == 2
    err = capsys.readouterr().err
    assert "'muggg' is not in the map" in err and "mug" in err and len(err.strip().splitlines()) == 1
    assert main(["localize", str(map_dir)]) == 2
    assert "TAG or --all" in capsys.readouterr().err
    assert main(["localize", str(map_dir), "mug", "--levels", "0,x"]) == 2
    assert "--levels" in capsys.readouterr().err
    cap = ["--recompute", "--far-cap", "100", "--max-frustum-voxels", "1000"]
    assert main(["localize", str(map_dir), "mug", *cap]) == 0
    # far_m is 4 m here, so the cap does not bite; a far plane of 100 m does
    tm = small_map()
    tm.viewpoints.far_m[:] = 100.0
    artifacts.save_map(map_dir, tm)
    assert main(["localize", str(map_dir), "mug", *cap]) == 2
    assert "max_frustum_voxels" in capsys.readouterr().err
    assert main(["info", str(map_dir / "nope")]) == 2


def test_info(map_dir, capsys):
    main(["localize", str(map_dir), "--all"])
    capsys.readouterr()
    assert main(["info", str(map_dir), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    c = s["counts"]
    assert (c["viewpoints"], c["viewpoints_kept"], c["viewpoints_dropped"], c["unique_tags"]) == (4, 3, 1, 3)
    assert c["tag_viewpoint_pairs"] == 6 and c["proposals"] > 0
    assert s["dropped_reasons"] == {"mean depth 0.10 m < 0.6 m": 1}
    assert s["bytes_on_disk"]["viewpoints.parquet"] == (map_dir / "viewpoints.parquet").stat().st_size
    assert s["bytes_in_memory"] == small_map().nbytes()
    assert main(["info", str(map_dir)]) == 0
    out = capsys.readouterr().out
    assert "bytes on disk" in out and "bytes in memory" in out


def test_map_written_by_another_tool_loads_and_localizes(tmp_path, capsys):
    """Only viewpoints.parquet and tags.parquet, plain pyarrow, no tagmap metadata, a variable-size
    list for the pose and int64 sizes: it must load and localize."""
    tm = small_map(kept=(True, True, True, True))
    vt = tm.viewpoints
    d = tmp_path / "foreign"
    d.mkdir()
    pq.write_table(
        pa.table(
            {
                "viewpoint_id": list(vt.viewpoint_id),
                "image_path": list(vt.image_path),
                "T_world_cam": [list(T.ravel()) for T in vt.T_world_cam],
                "fx": vt.fx,
                "fy": vt.fy,
                "cx": vt.cx,
                "cy": vt.cy,
                "width": vt.width.astype(np.int64),
                "height": vt.height.astype(np.int64),
                "near_m": vt.near_m.astype(np.float64),
                "far_m": vt.far_m,
                "depth_mean_m": vt.depth_mean_m,
                "depth_median_m": vt.depth_median_m,
                "depth_p80_m": vt.depth_p80_m,
                "kept": vt.kept,
                "filter_reason": pa.nulls(len(vt), pa.string()),
            }
        ),
        d / "viewpoints.parquet",
    )
    tags, vids, conf = tm.pairs()
    pq.write_table(
        pa.table({"tag": tags, "viewpoint_id": list(vids), "confidence": conf.astype(np.float64)}), d / "tags.parquet"
    )
    assert main(["localize", str(d), "sofa", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows == localize_all(tm, tags=["sofa"]).to_pylist() and rows
    assert main(["localize", str(d), "--all"]) == 0
    assert (d / "proposals.parquet").exists()
