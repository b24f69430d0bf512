"""Hostile maps written with pyarrow (issue 20, items 2, 5-7, 9-11, 15, 16, 18-20): tag names that
are markup, maths, control characters or newlines; malformed manifests; named pipes where files
belong; output paths that would overwrite a map; a folder literally named ``~``; unreadable
folders in a tree; point goals far outside the map. Every answer is one line or an escaped page."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest
from hostile_maps import HOSTILE_TAGS, make_fifo, terminal_clean, write_foreign_map
from viz_maps import make_room_map

from tagmap.bounds import MAX_POINT_OUTSIDE_M
from tagmap.cli import main
from tagmap.errors import InputError
from tagmap.tools import TagMapTools

PY_MAIN = "import sys; from tagmap.cli import main; sys.exit(main())"


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> Path:
    return write_foreign_map(tmp_path_factory.mktemp("hostile") / "map")


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    return make_room_map(tmp_path_factory.mktemp("room") / "map", with_images=False)


def cli(*args, capsys) -> tuple[int, str, str]:
    """``tagmap ARGS`` in this process (as the console script runs it)."""
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def cli_proc(*args, timeout: float = 60, cwd=None, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", PY_MAIN, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
    )


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip() and "no manifest.json" not in ln]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --- item 11 and 6: names another tool wrote are read, and printed escaped -------------------------------------
@pytest.mark.parametrize(
    "args",
    [
        ["tags", "{map}"],
        ["localize", "{map}", "dining room"],
        ["localize", "{map}", "red\x1b[31mchair\x1b[0m"],
        ["localize", "{map}", "no such thing at all"],
        ["verify", "{map}"],
        ["info", "{map}"],
        ["find", "{root}", "dining room", "--near", "plain chair"],
        ["ask", "{map}", "take me to the red chair", "--no-llm"],
        ["view", "{map}", "-o", "{tmp}/v.html", "--tag", "safe\rOVERWRITTEN"],
    ],
)
def test_a_map_from_elsewhere_is_served_and_everything_printed_is_escaped(hostile, tmp_path, args, capsys):
    argv = [a.format(map=hostile, root=hostile.parent, tmp=tmp_path) for a in args]
    code, out, err = cli(*argv, capsys=capsys)
    assert code in (0, 1, 2), err
    assert terminal_clean(out + err), repr(out + err)
    assert "Traceback" not in err
    if argv[0] == "verify":  # only the missing manifest fails: the names are fine
        assert code == 1 and [ln for ln in out.splitlines() if ln.startswith("FAIL")] == [
            f"FAIL  manifest.json              {hostile}/manifest.json: missing; the map's files cannot be checked"
        ]
        assert "re-localize" not in out
    elif argv[1:3] == [str(hostile), "no such thing at all"]:
        assert code == 2 and "nearest tags by meaning" in one_line(err)
    else:
        assert code == 0, err
    if argv[0] == "tags":
        rows = out.splitlines()
        assert len(rows) == len(HOSTILE_TAGS)  # a newline in a name does not add a row
        assert "      5  dining\\nroom" in rows and "      5  red\\x1b[31mchair\\x1b[0m" in rows
        assert "      5  rtl\\u202eevil\\u202c" in rows and "      5  tab\\tin name" in rows
    if argv[0] == "find":
        rows = out.splitlines()
        box = "[-0.40 -0.30 0.00] - [-0.20 0.30 0.80]"
        assert rows == [f"map\tdining\\nroom#0\t5 votes\t{box}\t1.10 m from plain chair#0 (euclidean)"]


def test_the_tool_api_and_the_prompt_take_any_name(hostile):
    tools = TagMapTools.open(hostile)
    for tag in HOSTILE_TAGS:
        res = tools.localize_tag(tag)
        assert res["found"] and res["proposals"][0]["id"] == f"{tag}#0", tag
    goal = tools.set_navigation_goal("dining\nroom#0")
    assert goal["found"] and goal["goal"]["tag"] == "dining\nroom"


# --- item 6: our own builds normalise or refuse names at the edge ------------------------------------------------
def _scene_with_class(tmp_path: Path, class_name: str) -> Path:
    from pipeline_helpers import procedural_scene

    scene = procedural_scene(tmp_path / "scene", n_frames=8)
    doc = json.loads((scene / "instances.json").read_text())
    obj = next(i for i in doc["instances"] if i["kind"] == "object" and i["class"] == "couch")
    obj["class"] = class_name
    (scene / "instances.json").write_text(json.dumps(doc))
    return scene


def test_a_class_name_with_a_newline_builds_a_map_its_readers_serve(tmp_path, capsys):
    from tagmap.driver import build_map
    from tagmap.stages.options import BuildOptions

    scene = _scene_with_class(tmp_path, "dining\n  sofa ")
    out = tmp_path / "out"
    build_map(scene, out, BuildOptions.from_flat(tagger="labels"))
    code, text, err = cli("tags", out, capsys=capsys)
    assert code == 0 and "  dining sofa" in text.splitlines()[-1] + "".join(text.splitlines())
    assert cli("verify", out, capsys=capsys)[0] == 0
    code, text, err = cli("localize", out, "dining sofa", capsys=capsys)
    assert code == 0 and text.startswith("# dining sofa:"), err


@pytest.mark.parametrize(
    ("class_name", "why"),
    [("red\x1b[31mchair", "U+001B"), ("   ", "is empty"), ("\u202eriaho", "U+202E"), ("c" * 201, "201 characters")],
)
def test_a_class_name_a_reader_would_refuse_stops_the_build_in_one_line(tmp_path, class_name, why):
    from tagmap.driver import build_map
    from tagmap.stages.options import BuildOptions

    scene = _scene_with_class(tmp_path, class_name)
    out = tmp_path / "out"
    with pytest.raises(InputError) as err:
        build_map(scene, out, BuildOptions.from_flat(tagger="labels"))
    msg = str(err.value)
    assert msg.startswith(f"{scene / 'instances.json'}: instance ") and why in msg and "\n" not in msg
    assert "fix the class in instances.json" in msg
    assert not (out / "tags.parquet").exists()  # nothing published


def test_label_tables_tag_lists_and_tagger_outputs_are_checked(tmp_path):
    from tagmap.stages.tagging import TagItem, tag_in_chunks
    from tagmap.taggers.labels import read_label_table
    from tagmap.taggers.ram import read_tag_list

    table = tmp_path / "labels.tsv"
    table.write_text("id\ttag\n1\tcoffee   table\n")
    assert read_label_table(table) == {1: "coffee table"}
    table.write_text("1\tbell\x07\n")
    with pytest.raises(InputError, match=r"labels.tsv: label id 1: the tag name 'bell\\x07' holds the control"):
        read_label_table(table)
    tags = tmp_path / "tags.txt"
    tags.write_text("chair\nnight  stand\nevil\u202eorder\n")
    with pytest.raises(InputError, match=r"tags.txt: line 3: the tag name .* holds the control character U\+202E"):
        read_tag_list(tags)

    items = [TagItem(f"v{i}", f"v{i}.png") for i in range(3)]

    def plugin(batch, names):
        return [[(n, 0.9)] for n in names[: len(batch)]]

    rows = tag_in_chunks(items, lambda b: plugin(b, [" a\tb ", "a b", "c"]), lambda it: it, tmp_path / "c1", 3)
    assert [r[0] for r in rows] == ["a b", "a b", "c"]
    with pytest.raises(InputError, match="the tagger's output for viewpoint 'v1': the tag name 'x\\\\ny\\\\x1b'"):
        tag_in_chunks(items, lambda b: plugin(b, ["ok", "x\ny\x1b", "c"]), lambda it: it, tmp_path / "c2", 3)
    assert not list((tmp_path / "c2").glob("chunk-*.json"))  # nothing half-written


# --- items 2 and 10: the viewer in a real browser -------------------------------------------------------------------
def test_viewer_data_block_holds_no_angle_bracket(hostile, tmp_path):
    from tagmap.viz.scene import MapScene
    from tagmap.viz.viewer import build_view

    page, _ = build_view(MapScene.open(hostile), max_triangles=0)
    block = re.search(r'<script type="application/json" id="tagmap-data">(.*?)</script>', page, re.S).group(1)
    assert "<" not in block and "\\u003c!--" in block
    data = json.loads(block)
    assert sorted(t[0] for t in data["tags"]) == sorted(HOSTILE_TAGS)
    assert page.count("</script>") == page.count("<script")  # no tag closed a script early


def test_browser_renders_hostile_names_as_text(hostile, tmp_path, capsys):
    from test_viewer import dump_dom, errors_of, status_of

    html = tmp_path / "v.html"
    code, _, err = cli("view", hostile, "-o", html, "--tag", "<!-- not a comment", capsys=capsys)
    assert code == 0, err
    dom = dump_dom(tmp_path, html.as_uri())
    assert errors_of(dom) == "", errors_of(dom)
    assert status_of(dom)["rendered"] == "1" and status_of(dom)["tag"] == "&lt;!-- not a comment"
    assert "<title>tag map: map</title>" in dom  # the script in a tag name did not run
    for tag in ("<a href='https://evil.example/'>click</a>", "<span style='font-size:200px'>big</span>"):
        dom = dump_dom(tmp_path, html.as_uri() + "#tag=" + quote(tag))
        assert errors_of(dom) == "" and status_of(dom)["rendered"] == "1"
        assert not re.findall(r'<a [^>]*href="https://evil', dom)  # no link was made
        assert not re.findall(r"<tspan[^>]*200px", dom)  # no style was applied
        legend = re.findall(r'<text class="legendtext"[^>]*>(.*?)</text>', dom, re.S)
        shown = tag.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
        assert any(t.startswith(f"{shown}#0 (") for t in legend), legend  # the name is there, as text


# --- item 9: topdown draws a name with $...$ as text ----------------------------------------------------------------
def test_topdown_draws_names_and_folders_with_dollar_signs(tmp_path, capsys):
    maths = "$x^$ breaks $\\frac{1}{0}$"  # not even valid mathtext
    d = write_foreign_map(tmp_path / "$\\bad{$ scene", tags=[maths, "price $5", "chair"])
    png = tmp_path / "t.png"
    code, _, err = cli("topdown", d, "-o", png, "--tag", maths, "--tag", "price $5", capsys=capsys)
    assert code == 0, err
    assert png.stat().st_size > 1000 and "2 boxes of 2 tags" in err


# --- item 5: a malformed manifest is refused in one line, and skipped by find / catalog -----------------------------
@pytest.mark.parametrize(
    ("manifest", "words"),
    [
        ("[]", "holds a JSON list, not an object"),
        ("null", "holds a JSON null, not an object"),
        ('"a string"', "holds a JSON string, not an object"),
        ("[" * 100_000 + "]" * 100_000, "nested too deeply to read"),
        ('{"schema_version": []}', "schema_version '[]' is not MAJOR.MINOR"),
        ('{"schema_version": "x.1"}', "schema_version 'x.1' is not MAJOR.MINOR"),
        ("\xff\xfe", "not UTF-8 text"),
        ("{", "not valid JSON"),
    ],
)
def test_a_malformed_manifest_is_one_line_for_every_reader(tmp_path, manifest, words, capsys):
    d = write_foreign_map(tmp_path / "map", tags=["chair", "table"])
    (d / "manifest.json").write_bytes(manifest.encode("latin-1") if manifest == "\xff\xfe" else manifest.encode())
    for args in (
        ["tags", d],
        ["localize", d, "chair"],
        ["ask", d, "chair", "--no-llm"],
        ["view", d, "-o", tmp_path / "v.html"],
    ):
        code, out, err = cli(*args, capsys=capsys)
        line = one_line(err)
        assert code == 2 and f"{d / 'manifest.json'}: " in line and words in line, (args, err)
        assert "rebuild the map" in line or "upgrade" in line
    assert not (tmp_path / "v.html").exists()
    code, out, err = cli("verify", d, capsys=capsys)
    assert code == 1 and "Traceback" not in err
    assert out.splitlines()[0].startswith("FAIL  manifest.json") and words in out.splitlines()[0]


def test_find_and_catalog_skip_a_map_with_a_malformed_manifest_and_name_it(tmp_path, capsys):
    root = tmp_path / "maps"
    write_foreign_map(root / "good", tags=["chair", "table"])
    bad = write_foreign_map(root / "bad", tags=["chair"])
    (bad / "manifest.json").write_text("[]")
    code, out, err = cli("find", root, "chair", capsys=capsys)
    assert code == 0 and [ln.split("\t")[:2] for ln in out.splitlines()] == [["good", "chair#0"]]
    assert f"tagmap find: skipped bad: {bad / 'manifest.json'}: holds a JSON list" in err
    assert "in 1 of 2 maps (0 localized on the fly, 1 skipped)" in err
    code, out, err = cli("catalog", root, "-o", tmp_path / "cat.parquet", capsys=capsys)
    assert (
        code == 0
        and "tagmap catalog: skipped bad: " in err
        and "from 2 maps (0 localized on the fly, 1 skipped)" in err
    )
    import pyarrow.parquet as pq

    assert sorted(set(pq.read_table(tmp_path / "cat.parquet").column("scene").to_pylist())) == ["good"]


# --- item 19: folders find and catalog cannot read are counted -----------------------------------------------------
def _too_deep(base: Path) -> Path:
    """A folder whose path is longer than the system's PATH_MAX: listing it fails (ENAMETOOLONG)."""
    fd = os.open(base, os.O_RDONLY)
    name = "d" * 250
    try:
        for _ in range(18):
            os.mkdir(name, dir_fd=fd)
            nxt = os.open(name, os.O_RDONLY, dir_fd=fd)
            os.close(fd)
            fd = nxt
    finally:
        os.close(fd)
    return base / name


def test_find_and_catalog_say_how_many_folders_they_could_not_read(tmp_path, capsys):
    root = tmp_path / "maps"
    write_foreign_map(root / "good", tags=["chair"])
    (root / "deep").mkdir()
    _too_deep(root / "deep")
    code, out, err = cli("find", root, "chair", capsys=capsys)
    assert code == 0 and out.splitlines()[0].startswith("good\tchair#0")
    skipped = [ln for ln in err.splitlines() if ln.startswith("tagmap find: skipped deep/ddd")]
    assert len(skipped) == 1 and "folder cannot be read (File name too long)" in skipped[0]
    assert "in 1 of 1 maps (0 localized on the fly, 1 skipped)" in err
    code, out, err = cli("catalog", root, "-o", tmp_path / "c.parquet", capsys=capsys)
    assert code == 0 and "(0 localized on the fly, 1 skipped)" in err


# --- item 18: a named pipe where a file belongs never hangs a command ------------------------------------------------
@pytest.mark.parametrize("name", ["tags.parquet", "manifest.json", "proposals.parquet"])
def test_a_fifo_in_a_map_is_refused_at_once(tmp_path, name):
    root = tmp_path / "maps"
    d = write_foreign_map(root / "m", tags=["chair", "table"])
    if name != "manifest.json":
        (d / "manifest.json").write_text('{"schema_version": "1.0"}')  # a manifest without hashes: no check reads it
    make_fifo(d / name)
    commands = [["localize", d, "chair"], ["verify", d], ["find", root, "chair"]]  # each reads all three
    if name != "proposals.parquet":
        commands += [["tags", d], ["ask", d, "chair", "--no-llm"], ["catalog", root, "-o", tmp_path / "c.parquet"]]
    for args in commands:
        t0 = time.perf_counter()
        p = cli_proc(*args, timeout=60)
        assert time.perf_counter() - t0 < 30
        assert "Traceback" not in p.stderr and terminal_clean(p.stdout + p.stderr)
        text = p.stdout + p.stderr
        assert f"{d / name}: is a named pipe (FIFO), not a file" in text, (args, text)
        assert p.returncode in (0, 1, 2)


# --- item 16: deeply nested JSON in --path ----------------------------------------------------------------------------
def test_deeply_nested_ask_json_is_one_line(room, tmp_path, capsys):
    ask = tmp_path / "ask.json"
    ask.write_text('{"goal": ' + "[" * 200_000 + "]" * 200_000 + "}")
    code, _, err = cli("view", room, "-o", tmp_path / "v.html", "--path", ask, capsys=capsys)
    assert code == 2 and f"{ask}: its JSON is nested too deeply to read" in one_line(err)
    deep: list = [1.0]
    for _ in range(500):  # readable JSON, but no three numbers
        deep = [deep]
    ask.write_text(json.dumps({"goal": {"point": deep}, "path": None}))
    code, _, err = cli("topdown", room, "-o", tmp_path / "t.png", "--path", ask, capsys=capsys)
    assert code == 2 and "goal.point must be 3 finite numbers" in one_line(err)
    assert not (tmp_path / "v.html").exists() and not (tmp_path / "t.png").exists()


# --- item 15: -o FILE refuses a missing folder, a folder, and the map's own files -----------------------------------
@pytest.mark.parametrize("command", ["view", "catalog", "topdown", "export"])
def test_output_files_never_replace_a_map_file_nor_create_folders(room, tmp_path, command, capsys):
    ext = {"view": "html", "catalog": "parquet", "topdown": "png", "export": "ply"}[command]
    head = [command, room.parent if command == "catalog" else room]
    tail = ["--format", "ply"] if command == "export" else []
    before = {p.name: p.read_bytes() for p in room.iterdir() if p.is_file()}
    cases = [
        (tmp_path / "no" / "such" / f"x.{ext}", "does not exist; create it first"),
        (tmp_path / f"dir.{ext}", "is a folder"),
        (
            room / "tags.parquet" if ext == "parquet" else room / f"mesh.{ext}" if ext == "ply" else None,
            "the map's own",
        ),
        (room / "stages" / f"x.{ext}", "inside the folder stages/ of the map"),
    ]
    (tmp_path / f"dir.{ext}").mkdir()
    (room / "stages").mkdir(exist_ok=True)
    for target, words in cases:
        if target is None:
            continue
        code, _, err = cli(*head, "-o", target, *tail, capsys=capsys)
        assert code == 2 and words in one_line(err), (target, err)
    assert not (tmp_path / "no").exists()
    assert {p.name: p.read_bytes() for p in room.iterdir() if p.is_file()} == before
    ok = tmp_path / f"fine.{ext}"
    code, _, err = cli(*head, "-o", ok, *tail, capsys=capsys)
    assert code == 0 and ok.is_file(), err
    (room / "stages").rmdir()


# --- item 7: a folder literally named ~ is that folder, never the home folder ---------------------------------------
def test_a_map_in_a_folder_named_tilde_stays_there(tmp_path):
    from pipeline_helpers import procedural_scene

    home = tmp_path / "home"
    home.mkdir()
    cwd = tmp_path / "work"
    cwd.mkdir()
    scene = procedural_scene(tmp_path / "scene", n_frames=8)
    env = {"HOME": str(home)}
    build = (
        "import sys; from tagmap.driver import build_map; from tagmap.stages.options import BuildOptions; "
        "build_map(sys.argv[1], '~', BuildOptions.from_flat(tagger='labels'))"
    )
    p = subprocess.run(
        [sys.executable, "-c", build, str(scene)], cwd=cwd, env={**os.environ, **env}, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert (cwd / "~" / "viewpoints.parquet").is_file() and list(home.iterdir()) == []
    p = cli_proc("localize", "~", "--all", cwd=cwd, env=env)
    assert p.returncode == 0, p.stderr
    assert (cwd / "~" / "proposals.parquet").is_file() and list(home.iterdir()) == []
    p = cli_proc("catalog", "~", "-o", "~/catalog.parquet", cwd=cwd, env=env)
    assert p.returncode == 0 and (cwd / "~" / "catalog.parquet").is_file() and list(home.iterdir()) == [], p.stderr
    p = cli_proc("info", "~", cwd=cwd, env=env)
    assert p.returncode == 0 and "  proposals   " in p.stdout, p.stderr


# --- item 20: a point goal far outside the map is refused, a near one says how far it moved -------------------------
def test_point_goals_outside_the_map(room):
    tools = TagMapTools.open(room)
    lo, hi = tools.bounds()
    far = tools.set_navigation_goal([999.0, 999.0, 999.0])
    assert far["found"] is False and "m outside the map" in far["message"] and tools.goal is None
    just = [float(hi[0]) + MAX_POINT_OUTSIDE_M + 0.5, float(lo[1] + hi[1]) / 2, 1.0]
    assert tools.set_navigation_goal(just)["found"] is False
    near = [3.0, 2.0, float(hi[2]) + 1.5]  # above the open room: 1.5 m outside, a graph node below it
    res = tools.set_navigation_goal(near)
    assert res["found"] and res["goal"]["method"] == "pose_graph"
    moved = float(np.linalg.norm(np.array(res["goal"]["point"]) - near))
    assert res["goal"]["moved_m"] == pytest.approx(moved, abs=1e-5) and moved >= 1.5
    inside = tools.set_navigation_goal([3.0, 2.0, 1.4])
    assert inside["found"] and 0 <= inside["goal"]["moved_m"] < 2.0
    region = tools.set_navigation_goal("chair#0")
    assert "moved_m" not in region["goal"]  # a region's goal is where to stand for it
