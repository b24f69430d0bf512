"""tagmap find and tagmap catalog over a folder of maps: which folders are maps, normalised tags,
maps localized on the fly, --near with the tool API's distance, the catalog's schema and the
DuckDB queries of docs/artifacts.md (run as they are written there)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
from viz_maps import PROPOSALS, make_room_map, tagmap_cli

from tagmap.collection import catalog, find, iter_map_dirs, write_catalog
from tagmap.localization import localize_all
from tagmap.mapdir import artifacts
from tagmap.tools import TagMapTools

REPO = Path(__file__).resolve().parents[1]

KITCHEN = {
    "Fridge": [("Fridge#0", 6, (0.2, 3.2, 0.0, 0.9, 3.9, 1.8))],
    "microwave": [("microwave#0", 4, (1.2, 3.4, 0.9, 1.6, 3.8, 1.2))],
    "chair": [("chair#0", 3, (2.0, 2.0, 0.0, 2.5, 2.5, 0.9))],
}
KITCHEN_VIEWS = {"Fridge": range(0, 6), "microwave": range(2, 8), "chair": range(4, 9)}
BEDROOM = {
    "bed": [("bed#0", 7, (0.3, 0.3, 0.0, 2.3, 1.9, 0.6)), ("bed#1", 2, (4.0, 3.0, 0.0, 4.5, 3.5, 0.5))],
    "chair": [("chair#0", 5, (5.0, 3.0, 0.0, 5.5, 3.5, 0.9))],
}
BEDROOM_VIEWS = {"bed": range(0, 9), "chair": range(3, 6)}


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("maps")
    make_room_map(r / "room", with_images=False)  # chair, coffee table, sofa, window; pose graph
    make_room_map(
        r / "kitchen", proposals=KITCHEN, tag_views=KITCHEN_VIEWS, with_graph=False, with_images=False, with_mesh=False
    )
    make_room_map(
        r / "bedroom",
        proposals=BEDROOM,
        tag_views=BEDROOM_VIEWS,
        with_graph=False,
        with_images=False,
        with_mesh=False,
        manifest=False,
    )  # another tool's map: no manifest
    make_room_map(
        r / "site" / "flat 3",
        proposals={},
        with_proposals=False,
        with_graph=False,
        with_images=False,
        with_mesh=False,
        tag_views={"fridge": range(0, 12), "coffee_table": range(0, 12)},
    )
    # not maps, or not to be entered
    make_room_map(r / "room" / "stages" / "proposals-abc", with_images=False, with_graph=False, with_mesh=False)
    make_room_map(r / ".hidden", with_images=False, with_graph=False, with_mesh=False)
    (r / "notes").mkdir()
    shutil.copy(r / "room" / artifacts.VIEWPOINTS_FILE, r / "notes" / artifacts.VIEWPOINTS_FILE)  # tags missing
    (r / "broken").mkdir()
    (r / "broken" / artifacts.MANIFEST_FILE).write_text(json.dumps(artifacts.build_manifest()))  # a map, incomplete
    return r


def test_map_directories(root):
    found = [d.relative_to(root).as_posix() for d in iter_map_dirs(root)]
    assert found == ["bedroom", "broken", "kitchen", "room", "site/flat 3"]


def test_find_matches_normalised_tags_and_names_the_scenes(root):
    res = find(root, "FRIDGE")
    assert [(m["scene"], m["tag"], m["proposal_id"]) for m in res.matches][0] == ("kitchen", "Fridge", "Fridge#0")
    assert {m["scene"] for m in res.matches} == {"kitchen", "site/flat 3"}
    k = res.matches[0]
    assert k["box"] == list(KITCHEN["Fridge"][0][2]) and k["votes"] == 6 and k["near"] is None
    assert k["map_dir"] == str((root / "kitchen").resolve())
    assert res.n_maps == 5 and res.n_maps_with_tag == 2 and res.n_localized == 1
    assert [s for s, _ in res.skipped] == ["broken"] and "tags.parquet" in res.skipped[0][1]
    assert [m["scene"] for m in find(root, "coffee  table").matches].count("room") == 1


def test_maps_without_proposals_are_localized_like_localize_all(root):
    res = find(root, "coffee table")
    flat = [m for m in res.matches if m["scene"] == "site/flat 3"]
    ref = localize_all(artifacts.load_map(root / "site" / "flat 3"), tags=["coffee_table"]).to_pylist()
    assert flat and [m["proposal_id"] for m in flat] == [r["proposal_id"] for r in ref]
    assert flat[0]["box"] == pytest.approx([ref[0][c] for c in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")])
    assert flat[0]["votes"] == ref[0]["votes"]


def test_near_uses_the_tool_distance_and_within_filters(root):
    # kitchen: no pose graph -> Euclidean between boxes; Fridge#0 x 0.2-0.9, microwave x 1.2-1.6: 0.3 m apart
    res = find(root, "fridge", near="Microwave")
    k = next(m for m in res.matches if m["scene"] == "kitchen")
    assert k["near"] == {"proposal_id": "microwave#0", "distance_m": pytest.approx(0.3), "method": "euclidean"}
    assert all(m["scene"] != "site/flat 3" for m in res.matches)  # no microwave there
    assert [m["scene"] for m in find(root, "fridge", near="microwave", within_m=0.5).matches] == ["kitchen"]
    assert find(root, "fridge", near="microwave", within_m=0.25).matches == []
    # room: a pose graph -> the same answer as the tool API's region_region_dist
    res = find(root, "chair", near="sofa")
    room = {m["proposal_id"]: m["near"] for m in res.matches if m["scene"] == "room"}
    tools = TagMapTools.open(root / "room")
    for pid, n in room.items():
        want = tools.region_region_dist(pid, "sofa#0")
        assert n["method"] == want["method"] == "pose_graph" and n["distance_m"] == pytest.approx(want["distance_m"])
    # bedroom: each bed proposal gets its nearest chair
    bed = {m["proposal_id"]: m["near"]["distance_m"] for m in find(root, "bed", near="chair").matches}
    assert bed["bed#1"] == pytest.approx(0.5) and bed["bed#0"] == pytest.approx(np.hypot(5.0 - 2.3, 3.0 - 1.9))


def test_cli_find(root):
    proc = tagmap_cli("find", root, "fridge", "--near", "microwave", "--within", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert [(m["scene"], m["proposal_id"], m["near"]["proposal_id"]) for m in out] == [
        ("kitchen", "Fridge#0", "microwave#0")
    ]
    assert set(out[0]) == {"scene", "map_dir", "tag", "proposal_id", "box", "votes", "near"}
    assert "skipped broken" in proc.stderr and "1 proposals of 'fridge'" in proc.stderr
    text = tagmap_cli("find", root, "bed")
    assert text.returncode == 0 and text.stdout.splitlines()[0].startswith("bedroom\tbed#0\t7 votes")
    bad = tagmap_cli("find", root, "bed", "--within", "2")
    assert bad.returncode == 2 and "--within-m needs --near" in bad.stderr
    bad = tagmap_cli("find", root / "notes", "bed")
    assert bad.returncode == 2 and "no map directories" in bad.stderr and "Traceback" not in bad.stderr


@pytest.fixture(scope="module")
def catalog_file(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cat") / "catalog.parquet"
    proc = tagmap_cli("catalog", root, "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert "from 5 maps" in proc.stderr and "1 skipped" in proc.stderr
    return out


def test_catalog_rows(root, catalog_file):
    t = pq.read_table(catalog_file)
    meta = json.loads(t.schema.metadata[b"tagmap"])
    assert meta["artifact"] == "catalog" and meta["schema"] == json.loads(
        (REPO / "schemas" / "catalog.schema.json").read_text()
    )
    rows = t.to_pylist()
    keys = [(r["scene"], r["tag"]) for r in rows]
    assert len(keys) == len(set(keys)) == 4 + 3 + 2 + 2
    room = {r["tag"]: r for r in rows if r["scene"] == "room"}
    assert room["chair"]["n_viewpoints"] == 8 and room["chair"]["n_proposals"] == 2
    assert room["chair"]["best_proposal_id"] == "chair#0" and room["chair"]["best_votes"] == 8
    assert [room["chair"][f"best_{c}"] for c in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")] == list(
        PROPOSALS["chair"][0][2]
    )
    assert room["window"]["n_proposals"] == 0 and room["window"]["best_proposal_id"] is None
    assert (
        room["chair"]["has_pose_graph"] and room["chair"]["has_mesh"] and room["chair"]["world_up"] == "[0.0, 0.0, 1.0]"
    )
    assert room["chair"]["proposals_source"] == "proposals.parquet" and room["chair"]["tagmap_version"]
    flat = [r for r in rows if r["scene"] == "site/flat 3"]
    assert {r["proposals_source"] for r in flat} == {"localized"} and {r["tag_normalised"] for r in flat} == {
        "fridge",
        "coffee table",
    }
    bedroom = [r for r in rows if r["scene"] == "bedroom"]
    assert {r["tagmap_version"] for r in bedroom} == {None}  # no manifest: its fields are null
    table, info = catalog(root, localize=False)
    assert {r["n_proposals"] for r in table.to_pylist() if r["scene"] == "site/flat 3"} == {None}


def test_catalog_schema_is_documented():
    doc = json.loads((REPO / "schemas" / "catalog.schema.json").read_text())
    assert doc["artifact"] == "catalog" and doc["schema_version"] == "1.0"
    docs = (REPO / "docs" / "artifacts.md").read_text()
    for c in doc["columns"]:
        assert f"| `{c['name']}` | {c['type']} |" in docs, c["name"]


def documented_queries() -> list[str]:
    text = (REPO / "docs" / "artifacts.md").read_text()
    section = text[text.index("### DuckDB over the maps and the catalog") :]
    section = section[: section.index("### `catalog.parquet`")]
    return re.findall(r"```sql\n(.*?)```", section, re.S)


def test_documented_duckdb_queries_run_and_answer(root, catalog_file):
    queries = documented_queries()
    assert len(queries) == 5
    con = duckdb.connect()
    results = []
    for q in queries:
        sql = q.replace("'ROOT/", f"'{root}/").replace("'catalog.parquet'", f"'{catalog_file}'")
        results.append(con.sql(sql).fetchall())
    per_tag = {r[0]: r[1] for r in results[0]}
    # top level only, exact spelling; the glob enters the hidden folder that find and catalog skip
    assert per_tag["chair"] == 4 and per_tag["Fridge"] == 1 and "fridge" not in per_tag
    assert results[1] == []  # 'fridge' is spelt 'Fridge' at the top level: SQL matches exactly
    assert results[2] == [("kitchen", 6, 4)]
    common = {r[0]: (r[1], r[2]) for r in results[3]}
    assert common["chair"] == (3, 3) and common["fridge"] == (2, 2) and common["window"] == (1, 0)
    assert [r[:2] for r in results[4]] == [("bedroom", "bed#0")]
    assert results[4][0][2] == pytest.approx(2.0 * 1.6 * 0.6)


def test_write_catalog_is_atomic_and_validated(root, tmp_path):
    table, _ = catalog(root)
    out = write_catalog(tmp_path / "c.parquet", table)
    assert pq.read_table(out).num_rows == table.num_rows
    assert not list(tmp_path.glob(".*.tmp*"))
