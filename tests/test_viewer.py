"""tagmap view: one self-contained HTML file, its budget, and what a real headless browser draws.

The browser tests open the file from disk in Debian's chromium (installed by `make setup` and
`.ci/run`), take a screenshot and check rendered pixels and the selected tag's box colour, and read
`--dump-dom` for JavaScript errors (the page writes them into #js-errors)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from viz_maps import PROPOSALS, make_room_map, tagmap_cli

from tagmap.viz.scene import MAX_FRUSTA_PER_TAG, TOP_VOTES_RGB, MapScene, votes_rgb
from tagmap.viz.viewer import build_view, plotly_js, write_view

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    return make_room_map(tmp_path_factory.mktemp("room") / "map")


def page_data(page: str) -> dict:
    m = re.search(r'<script type="application/json" id="tagmap-data">(.*?)</script>', page, re.S)
    return json.loads(m.group(1))


def test_page_is_self_contained_and_carries_the_map(room):
    page, info = build_view(MapScene.open(room), tag="chair")
    source, version = plotly_js()
    assert source in page  # plotly.js embedded from the installed package, not fetched
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=|@import", page)
    data = page_data(page)
    assert data["initial_tag"] == "chair" and info["initial_tag"] == "chair"
    tags = {t[0]: t for t in data["tags"]}
    assert set(tags) == {"chair", "coffee table", "sofa", "window"}
    assert tags["chair"][1] == 8 and tags["window"][1] == 4  # viewpoint counts
    assert [p[0] for p in tags["chair"][2]] == ["chair#0", "chair#1"]
    assert tags["chair"][2][0][1:3] == [8, 0.5] and tags["chair"][2][0][3:] == list(PROPOSALS["chair"][0][2])
    assert tags["window"][2] == []  # seen, but no region
    assert len(tags["chair"][3]) == 8 and data["frusta"]["n"] == 12
    assert data["graph"] is not None and data["up"] == [0.0, 0.0, 1.0] and data["up_known"]
    assert info["n_triangles"] == data["mesh"]["n_triangles"] > 0
    assert info["bytes"] == len(page.encode()) <= 20_000_000


def test_mesh_is_decimated_to_the_triangle_budget(room):
    scene = MapScene.open(room)
    full = len(scene.mesh().triangles)
    assert full > 5000
    _, info = build_view(scene, max_triangles=2000)
    assert 500 < info["n_triangles"] <= 2000 and info["n_triangles_original"] == full


def test_the_file_budget_decimates_further(room):
    scene = MapScene.open(room)
    _, unbounded = build_view(scene)
    budget = unbounded["bytes"] - 150_000  # the full mesh does not fit: the page must shed triangles
    page, info = build_view(scene, max_bytes=budget)
    assert len(page.encode()) <= budget
    assert 0 < info["n_triangles"] < unbounded["n_triangles"]


def test_at_most_200_frusta_per_tag(tmp_path):
    n = 250
    make_room_map(tmp_path, with_mesh=False, with_graph=False, with_images=False, tag_views={"chair": range(12)})
    scene = MapScene.open(tmp_path)
    from viz_maps import room_viewpoints

    from tagmap.tag_map import TagMap

    vt = room_viewpoints(n=n)
    scene.tag_map = TagMap.from_dict(vt, {"chair": [f"v{i}" for i in range(n)]})
    rows, n_all = scene.frusta_rows("chair")
    assert n_all == n and len(rows) == MAX_FRUSTA_PER_TAG == 200 and len(set(rows.tolist())) == 200
    assert rows.min() == 0 and rows.max() == n - 1  # evenly spread over the capture, not the first 200
    data = page_data(build_view(scene)[0])
    assert len(data["tags"][0][3]) == 200 and data["tags"][0][4] == n


def test_votes_colour_scale():
    assert votes_rgb(8, 2, 8) == TOP_VOTES_RGB == (215, 25, 28)
    assert votes_rgb(2, 2, 8) == (254, 224, 139)
    assert votes_rgb(5, 5, 5) == TOP_VOTES_RGB  # one proposal: the top colour


def test_cli_view_writes_the_file_and_refuses_bad_input(room, tmp_path):
    out = tmp_path / "v.html"
    proc = tagmap_cli("view", room, "-o", out, "--tag", "Coffee_Table")
    assert proc.returncode == 0, proc.stderr
    assert (
        "wrote" in proc.stderr and "MB" in proc.stderr and page_data(out.read_text())["initial_tag"] == "coffee table"
    )
    bad = tagmap_cli("view", room, "-o", out, "--tag", "armchair")
    assert bad.returncode == 2 and "--tag 'armchair'" in bad.stderr and "Traceback" not in bad.stderr
    ask = tmp_path / "ask.json"
    ask.write_text("{not json")
    bad = tagmap_cli("view", room, "-o", tmp_path / "w.html", "--path", ask)
    assert bad.returncode == 2 and str(ask) in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "w.html").exists()  # nothing half-written


def test_view_draws_an_ask_path_and_goal(room, tmp_path):
    ask = tmp_path / "ask.json"
    ask.write_text(
        json.dumps(
            {
                "query": "somewhere to sit",
                "goal": {
                    "tag": "sofa",
                    "proposal_id": "sofa#0",
                    "box": list(PROPOSALS["sofa"][0][2]),
                    "votes": 5,
                    "point": [4.9, 1.5, 0.4],
                },
                "path": {"length_m": 3.2, "points": [[3.0, 2.0, 1.4], [4.0, 1.8, 1.4], [4.9, 1.5, 0.4]]},
            }
        )
    )
    from tagmap.viz.scene import read_ask_json

    data = page_data(build_view(MapScene.open(room), ask=read_ask_json(ask))[0])
    assert data["initial_tag"] == "sofa"  # the goal's tag, when --tag is not given
    assert data["ask"]["path"][-1] == [4.9, 1.5, 0.4] and data["ask"]["goal"]["proposal_id"] == "sofa#0"


# --- a real browser ---------------------------------------------------------------------------------------------
def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is missing in CI: .ci/run and make setup install Debian's chromium")
        pytest.skip("chromium is not installed (make setup installs it as root: apt-get install chromium)")
    return exe


def run_chromium(tmp_path: Path, url: str, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"
    cmd = [
        chromium(),
        *CHROMIUM_FLAGS,
        f"--user-data-dir={profile}",
        "--window-size=1280,900",
        "--virtual-time-budget=20000",
        *args,
        url,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


def dump_dom(tmp_path: Path, url: str) -> str:
    proc = run_chromium(tmp_path, url, "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def screenshot(tmp_path: Path, url: str) -> np.ndarray:
    from PIL import Image

    png = tmp_path / f"shot-{len(list(tmp_path.glob('shot-*')))}.png"
    proc = run_chromium(tmp_path, url, f"--screenshot={png}")
    assert png.is_file(), proc.stderr[-2000:]
    return np.asarray(Image.open(png).convert("RGB")).astype(int)


def status_of(dom: str) -> dict:
    m = re.search(r'<div id="status"([^>]*)>', dom)
    return dict(re.findall(r'data-([a-z]+)="([^"]*)"', m.group(1)))


def errors_of(dom: str) -> str:
    return re.search(r'<pre id="js-errors">(.*?)</pre>', dom, re.S).group(1)


def near(img: np.ndarray, rgb, tol: int = 30) -> np.ndarray:
    return np.all(np.abs(img - np.asarray(rgb)) <= tol, axis=2)


@pytest.fixture(scope="module")
def page(room, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("page") / "view.html"
    write_view(MapScene.open(room), out, tag="chair")
    return out


def test_browser_renders_the_scene_and_the_selected_tags_boxes(page, tmp_path):
    img = screenshot(tmp_path, page.as_uri())
    plot = img[60:880, 320:1260]  # right of the 300 px tag list, below plotly's mode bar
    background = near(plot, (255, 255, 255), 6)
    assert (~background).mean() > 0.10, "the 3D scene did not render"
    assert near(plot, MESH_GREY_RANGE[0], 60).sum() > 5000, "no mesh pixels"
    red = near(plot, TOP_VOTES_RGB, 35).sum()
    assert red > 150, f"the best chair box (votes colour {TOP_VOTES_RGB}) is not drawn: {red} pixels"
    # a tag without a region draws no box: the red was the selected tag's box
    img2 = screenshot(tmp_path, page.as_uri() + "#tag=window")
    assert near(img2[60:880, 320:1260], TOP_VOTES_RGB, 35).sum() < 20


MESH_GREY_RANGE = [(110, 125, 140)]  # the room's blue-grey (0.55, 0.62, 0.70) under plotly's lighting


def test_browser_logs_no_errors_and_takes_the_tag_from_the_fragment(page, tmp_path):
    dom = dump_dom(tmp_path, page.as_uri())
    assert errors_of(dom) == ""
    assert status_of(dom) == {"rendered": "1", "tag": "chair", "proposals": "2", "frusta": "8"}
    dom = dump_dom(tmp_path, page.as_uri() + "#tag=Coffee_Table")  # normalised, as find matches tags
    assert errors_of(dom) == "" and status_of(dom)["tag"] == "coffee table" and status_of(dom)["proposals"] == "1"
    dom = dump_dom(tmp_path, page.as_uri() + "#tag=armchair")
    assert "armchair: not a tag of this map" in dom and status_of(dom)["tag"] == "chair"


def test_browser_error_hook_reports_a_failing_script(page, tmp_path):
    """The check above can fail: a page whose script throws shows the error in the DOM."""
    broken = tmp_path / "broken.html"
    broken.write_text(page.read_text().replace("</body>", "<script>undefinedFunction();</script></body>"))
    dom = dump_dom(tmp_path, broken.as_uri())
    assert "undefinedFunction" in errors_of(dom)


def test_view_accepts_nan_fields_in_an_ask_answer(room, tmp_path):
    ask = tmp_path / "ask.json"  # Python's json writes NaN; the page's JSON must not carry it
    ask.write_text(
        '{"goal": {"tag": "sofa", "proposal_id": "sofa#0", "box": [4, 0.3, 0, 5.8, 1.1, 0.8], '
        '"point": [4.9, 1.5, 0.4], "yaw_rad": NaN}, "path": null}'
    )
    from tagmap.viz.scene import read_ask_json

    data = page_data(build_view(MapScene.open(room), ask=read_ask_json(ask))[0])
    assert data["ask"]["goal"]["yaw_rad"] is None and data["ask"]["path"] is None
