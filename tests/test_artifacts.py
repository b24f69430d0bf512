"""Round trips and schema checks of the tag-map artifacts; readers without the project's code."""

from __future__ import annotations

import json

import duckdb
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tagmap.errors import InputError, SchemaError
from tagmap.mapdir import artifacts
from tagmap.tag_map import TagMap
from tagmap.viewpoints import Intrinsics, Viewpoint, ViewpointTable, check_rigid


def _pose(tx: float, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [tx, 0.0, 0.0]
    return T


@pytest.fixture
def small_map() -> TagMap:
    K = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)
    vps = [
        Viewpoint(
            "frame-000",
            "images/000.jpg",
            _pose(0.0),
            K,
            far_m=3.0,
            depth_mean_m=1.5,
            depth_median_m=1.4,
            depth_p80_m=3.0,
        ),
        Viewpoint(
            "frame-001",
            "images/001.jpg",
            _pose(0.5, 0.3),
            K,
            far_m=2.5,
            depth_mean_m=1.2,
            depth_median_m=1.1,
            depth_p80_m=2.5,
        ),
        Viewpoint(
            "frame-002",
            "images/002.jpg",
            _pose(1.0, -0.2),
            K,
            far_m=2.0,
            depth_mean_m=0.4,
            depth_median_m=0.5,
            depth_p80_m=2.0,
            kept=False,
            filter_reason="mean depth 0.40 m < 0.6 m",
        ),
    ]
    vt = ViewpointTable.from_viewpoints(vps)
    return TagMap.from_dict(
        vt,
        {
            "fridge": {"frame-000": 0.9, "frame-001": 0.7},
            "chair": {"frame-001": None, "frame-002": 0.8},
            "table": ["frame-000"],
        },
    )


def test_tag_map_queries(small_map):
    assert small_map.unique_tags() == ["chair", "fridge", "table"]
    # frame-002 is not kept: it never counts
    assert small_map.tag_counts() == {"fridge": 2, "chair": 1, "table": 1}
    assert small_map.tag_counts(kept_only=False) == {"chair": 2, "fridge": 2, "table": 1}
    assert small_map.viewpoints_for("fridge") == ["frame-000", "frame-001"]
    obs = small_map.observations("fridge")
    np.testing.assert_allclose(obs.confidence, [0.9, 0.7], rtol=1e-6)
    assert np.isnan(small_map.observations("chair").confidence[0])
    assert small_map.tags_of("frame-001") == ["chair", "fridge"]
    assert "sofa" not in small_map and "fridge" in small_map


def test_duplicate_pairs_keep_highest_confidence(small_map):
    vt = small_map.viewpoints
    tm = TagMap(vt, ["cup", "cup", "cup"], ["frame-000", "frame-000", "frame-001"], [0.2, 0.6, None])
    assert tm.n_pairs == 2
    np.testing.assert_allclose(tm.observations("cup").confidence[:1], [0.6], rtol=1e-6)


def test_drop_and_merge(small_map):
    dropped = small_map.drop_viewpoints(["frame-000"])
    assert len(dropped.viewpoints) == 2
    assert "table" not in dropped
    assert dropped.viewpoints_for("fridge") == ["frame-001"]
    with pytest.raises(KeyError):
        small_map.drop_viewpoints(["nope"])

    with pytest.raises(ValueError, match="prefix"):
        small_map.merge(small_map)
    merged = small_map.merge(small_map, "s1/", "s2/")
    assert len(merged.viewpoints) == 6
    assert merged.tag_counts()["fridge"] == 4
    assert merged.viewpoints_for("table") == ["s1/frame-000", "s2/frame-000"]
    np.testing.assert_array_equal(merged.viewpoints.T_world_cam[3], small_map.viewpoints.T_world_cam[0])


def test_memory_is_compact(small_map):
    nb = small_map.nbytes()
    assert nb["total"] == nb["viewpoints"] + nb["tag_pairs"] + nb["tag_index"]
    # 5 pairs x (int32 row + float32 confidence)
    assert nb["tag_pairs"] == 5 * 8


def test_round_trip(tmp_path, small_map):
    artifacts.save_map(tmp_path, small_map, artifacts.build_manifest(tagger={"id": "labels@1"}))
    loaded = artifacts.load_map(tmp_path)
    for name in ("viewpoint_id", "image_path", "kept", "filter_reason"):
        assert list(getattr(loaded.viewpoints, name)) == list(getattr(small_map.viewpoints, name))
    np.testing.assert_array_equal(loaded.viewpoints.T_world_cam, small_map.viewpoints.T_world_cam)
    np.testing.assert_array_equal(loaded.viewpoints.far_m, small_map.viewpoints.far_m)
    assert loaded.tag_counts(kept_only=False) == small_map.tag_counts(kept_only=False)
    a, b = loaded.pairs(), small_map.pairs()
    assert a[0] == b[0] and list(a[1]) == list(b[1])
    np.testing.assert_array_equal(a[2], b[2])
    manifest = artifacts.read_manifest(tmp_path / "manifest.json")
    assert manifest["conventions"]["camera_axes"].startswith("OpenCV")
    assert manifest["tagger"] == {"id": "labels@1"}
    # every write was atomic: no temporaries remain
    assert not list(tmp_path.glob(".*tmp*"))


def test_parquet_carries_schema_and_types(tmp_path, small_map):
    artifacts.save_map(tmp_path, small_map)
    schema = pq.read_schema(tmp_path / "viewpoints.parquet")
    meta = json.loads(schema.metadata[b"tagmap"])
    assert meta["artifact"] == "viewpoints" and meta["schema_version"] == "1.1"
    assert meta["schema"] == json.loads((artifacts.SCHEMA_DIR / "viewpoints.schema.json").read_text())
    assert schema.field("T_world_cam").type == pa.list_(pa.float64(), 16)
    assert schema.field("width").type == pa.int32()
    assert schema.field("far_m").type == pa.float32()
    assert schema.field("fx").type == pa.float64()
    tags_schema = pq.read_schema(tmp_path / "tags.parquet")
    assert tags_schema.field("confidence").type == pa.float32()


def test_duckdb_and_pandas_read_without_tagmap(tmp_path, small_map):
    artifacts.save_map(tmp_path, small_map)
    con = duckdb.connect()
    rows = con.execute(
        f"""SELECT t.tag, count(*) AS n FROM '{tmp_path}/tags.parquet' t
            JOIN '{tmp_path}/viewpoints.parquet' v USING (viewpoint_id)
            WHERE v.kept GROUP BY t.tag ORDER BY n DESC, t.tag"""
    ).fetchall()
    assert rows == [("fridge", 2), ("chair", 1), ("table", 1)]
    pose = con.execute(
        f"SELECT T_world_cam FROM '{tmp_path}/viewpoints.parquet' WHERE viewpoint_id = 'frame-001'"
    ).fetchone()[0]
    np.testing.assert_allclose(np.array(pose).reshape(4, 4), _pose(0.5, 0.3))
    df = pd.read_parquet(tmp_path / "viewpoints.parquet")
    assert df.loc[df.viewpoint_id == "frame-002", "filter_reason"].item().startswith("mean depth")
    assert df["filter_reason"].isna().sum() == 2
    tags = pd.read_parquet(tmp_path / "tags.parquet")
    assert tags["confidence"].isna().sum() == 2  # chair@frame-001 and table
    assert set(tags.columns) == {"tag", "viewpoint_id", "confidence", "source"}  # schema 1.1


def test_foreign_map_directory_loads(tmp_path):
    """A map written by another tool, with only the required columns and loose types, loads."""
    poses = [list(_pose(x).ravel()) for x in (0.0, 1.0)]
    pq.write_table(
        pa.table(
            {
                "viewpoint_id": ["a", "b"],
                "image_path": ["a.png", "b.png"],
                "T_world_cam": poses,  # variable-size lists
                "fx": [500, 500],
                "fy": [500, 500],
                "cx": [320, 320],
                "cy": [240, 240],  # ints
                "width": [640, 640],
                "height": [480, 480],  # int64
                "far_m": [3.0, 3.0],  # float64
            }
        ),
        tmp_path / "viewpoints.parquet",
    )
    pq.write_table(pa.table({"tag": ["mug", "mug"], "viewpoint_id": ["a", "b"]}), tmp_path / "tags.parquet")
    tm = artifacts.load_map(tmp_path)
    assert tm.viewpoints_for("mug") == ["a", "b"]
    assert tm.viewpoints.near_m.tolist() == pytest.approx([0.2, 0.2])
    assert tm.viewpoints.kept.all()
    assert np.isnan(tm.observations("mug").confidence).all()


def test_missing_column_and_newer_major_fail_clearly(tmp_path, small_map):
    pq.write_table(pa.table({"viewpoint_id": ["a"]}), tmp_path / "viewpoints.parquet")
    with pytest.raises(SchemaError, match=r"viewpoints.parquet: missing required column 'T_world_cam'"):
        artifacts.read_viewpoints(tmp_path / "viewpoints.parquet")

    table = artifacts.viewpoints_to_arrow(small_map.viewpoints)
    meta = json.loads(table.schema.metadata[b"tagmap"])
    meta["schema_version"] = "2.0"
    pq.write_table(table.replace_schema_metadata({b"tagmap": json.dumps(meta).encode()}), tmp_path / "v2.parquet")
    with pytest.raises(SchemaError, match=r"v2.parquet: viewpoints schema version 2.0 is newer.*upgrade tagmap"):
        artifacts.read_viewpoints(tmp_path / "v2.parquet")


def test_tags_must_reference_known_viewpoints(tmp_path, small_map):
    artifacts.save_map(tmp_path, small_map)
    pq.write_table(pa.table({"tag": ["x"], "viewpoint_id": ["ghost"]}), tmp_path / "tags.parquet")
    with pytest.raises(SchemaError, match="'ghost'"):
        artifacts.load_map(tmp_path)
    with pytest.raises(InputError, match="not a map directory"):
        artifacts.load_map(tmp_path / "nowhere")


def test_garbage_parquet_is_a_clear_error(tmp_path):
    (tmp_path / "viewpoints.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(InputError, match="not a readable Parquet file"):
        artifacts.read_viewpoints(tmp_path / "viewpoints.parquet")


def test_check_rigid():
    assert check_rigid(_pose(1.0, 0.4)) is None
    bad = _pose(0.0)
    bad[0, 0] = 2.0
    assert "non-rigid" in check_rigid(bad)
    nan = _pose(0.0)
    nan[1, 3] = np.nan
    assert "NaN" in check_rigid(nan)


def test_schemas_are_plain_json():
    for name in ("viewpoints", "tags", "proposals", "pose_graph_nodes", "pose_graph_edges", "manifest"):
        doc = json.loads((artifacts.SCHEMA_DIR / f"{name}.schema.json").read_text())
        # viewpoints 1.1: optional depth_grid; tags 1.1: optional source (issue 13); manifest 1.1:
        # metric_scale and geometry (issue 22)
        minor = ("viewpoints", "tags", "manifest")
        assert doc["artifact"] == name and doc["schema_version"] == ("1.1" if name in minor else "1.0")


def test_docs_list_every_schema_column():
    docs = (artifacts.SCHEMA_DIR.parent / "docs" / "artifacts.md").read_text()
    for name in ("viewpoints", "tags", "proposals", "pose_graph_nodes", "pose_graph_edges"):
        doc = json.loads((artifacts.SCHEMA_DIR / f"{name}.schema.json").read_text())
        for c in doc["columns"]:
            assert f"| `{c['name']}` | {c['type']} |" in docs, (name, c["name"])


def test_artifacts_get_ordinary_permissions(tmp_path, small_map):
    """Atomic writes must not leave mkstemp's owner-only mode (shared or Docker-mounted outputs)."""
    import os
    import stat

    artifacts.save_map(tmp_path, small_map, artifacts.build_manifest())
    mask = os.umask(0)
    os.umask(mask)
    for name in ("viewpoints.parquet", "tags.parquet", "manifest.json"):
        mode = stat.S_IMODE((tmp_path / name).stat().st_mode)
        assert mode == 0o666 & ~mask, (name, oct(mode))


def test_look_at_gives_opencv_camera_to_world():
    from tagmap.viewpoints import look_at

    T = look_at([1.0, 2.0, 1.5], [0.0, 1.0, 0.0])  # at 1.5 m, looking along +y, world z up
    assert check_rigid(T) is None
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # z = forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y = down
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)  # x = right
    np.testing.assert_allclose(T[:3, 3], [1, 2, 1.5])
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 1])


def test_replace_dir_swaps_whole_folders(tmp_path):
    from tagmap.mapdir.atomic import replace_dir

    final = tmp_path / "scene"
    final.mkdir()
    (final / "old.txt").write_text("old")
    new = tmp_path / ".scene.new"
    new.mkdir()
    (new / "new.txt").write_text("new")
    replace_dir(new, final)
    assert sorted(p.name for p in final.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # nothing moved aside is left
