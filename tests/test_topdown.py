"""tagmap topdown and the one plotting module: world up (known or estimated), the orthographic
projection, the scale bar, and the evaluation plots' legend and byte axes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from viz_maps import PROPOSALS, make_room_map, rotation_about, tagmap_cli

from tagmap.viz import plotting
from tagmap.viz.scene import MapScene, estimate_up, manifest_up, up_basis


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_manifest_up_forms():
    assert manifest_up({"conventions": {"world_up": {"vector": [0, 0, 2], "source": "gravity"}}})[0].tolist() == [
        0,
        0,
        1,
    ]
    assert manifest_up({"conventions": {"world_up": [0, -1, 0]}})[0].tolist() == [0, -1, 0]
    assert manifest_up({"conventions": {"world_up": "-y"}})[0].tolist() == [0, -1, 0]
    for unknown in (
        {"conventions": {"world_up": "unknown"}},
        {"conventions": {"world_up": {"vector": None}}},
        None,
        {},
    ):
        assert manifest_up(unknown)[0] is None


def test_up_basis_is_right_handed_and_identity_for_z():
    np.testing.assert_allclose(up_basis([0, 0, 1]), np.eye(3), atol=1e-12)
    for up in ([0, 1, 0], [1, 0, 0], [0.3, -0.5, 0.8]):
        B = up_basis(up)
        np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(B) == pytest.approx(1.0)
        np.testing.assert_allclose(B[2], np.asarray(up) / np.linalg.norm(up))


def test_up_is_estimated_from_cameras_and_refined_by_the_floor(tmp_path):
    """A room turned by 35 degrees, cameras pitched down 15 degrees: the cameras alone are
    several degrees off; with the mesh's horizontal surfaces the estimate is the true up."""
    R = rotation_about([1, 2, 0.5], 35.0)
    true_up = R @ [0, 0, 1]
    d = make_room_map(tmp_path / "turned", rotation=R, with_proposals=False)
    scene = MapScene.open(d)
    vt = scene.viewpoints
    half = vt.T_world_cam[:5]  # cameras looking one way: their pitch does not cancel out
    cams_only, _ = estimate_up(half)
    assert 3.0 < angle_deg(cams_only, true_up) < 20.0
    m = scene.mesh()
    refined, source = estimate_up(half, np.asarray(m.vertices), np.asarray(m.triangles))
    assert angle_deg(refined, true_up) < 0.5 and "floor" in source
    up = scene.world_up()
    assert not up.known and "cameras" in up.source and "floor" in up.source
    assert angle_deg(up.vector, true_up) < 0.5
    assert "estimated" in up.note() and "unknown" in up.note() and "\n" not in up.note()


def test_topdown_puts_boxes_where_they_are_and_draws_a_scale_bar(tmp_path):
    d = make_room_map(tmp_path / "room")
    scene = MapScene.open(d)
    fig, info = plotting.topdown_figure(scene, plotting.TopdownOptions(tags=["sofa"]))
    assert info["up_known"] and info["n_boxes"] == 1 and info["scale_bar_m"] == 1.0
    assert info["floor_height_m"] == pytest.approx(0.0, abs=0.03)
    ax = fig.axes[0]
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
    h = img.shape[0]
    x0, y0, _, x1, y1, _ = PROPOSALS["sofa"][0][2]
    px, py = ax.transData.transform(((x0 + x1) / 2, (y0 + y1) / 2))
    from matplotlib.colors import to_rgb

    orange = np.array(to_rgb(plotting.TAG_COLOURS[0])) * 255
    pix = img[int(h - py), int(px)]
    # the filled box (alpha 0.25 over the floor) is orange-tinted where the sofa is, not elsewhere
    assert pix[0] > pix[2] + 25, pix
    mirror = img[int(h - ax.transData.transform(((x0 + x1) / 2, 4.0 - (y0 + y1) / 2))[1]), int(px)]
    assert not (mirror[0] > mirror[2] + 25), mirror
    assert orange[0] > orange[2]
    texts = [t.get_text() for t in ax.texts]
    assert "sofa#0 (5)" in texts
    bars = [a for a in ax.artists if type(a).__name__ == "AnchoredSizeBar"]
    assert len(bars) == 1 and bars[0].txt_label.get_text() == "1 m"
    plotting._pyplot().close(fig)


def test_topdown_of_a_turned_room_matches_the_upright_one(tmp_path):
    """Estimated up gives the same floor plan: the slice covers the same area."""
    up_right = MapScene.open(make_room_map(tmp_path / "a", with_proposals=False))
    turned = MapScene.open(
        make_room_map(tmp_path / "b", rotation=rotation_about([1, 2, 0.5], 35.0), with_proposals=False)
    )
    areas = []
    for scene in (up_right, turned):
        fig, info = plotting.topdown_figure(scene, plotting.TopdownOptions())
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
        areas.append(int((np.abs(img - 0.35 * 255) < 6).all(axis=2).sum()))  # wall pixels (dark grey)
        plotting._pyplot().close(fig)
    assert areas[0] > 2000
    assert abs(areas[1] - areas[0]) < 0.15 * areas[0], areas


def test_nice_scale_bar_lengths():
    assert plotting.nice_length(9.3) == 1.0
    assert plotting.nice_length(30.0) == 5.0
    assert plotting.nice_length(0.8) == 0.1
    assert plotting.nice_length(12.0) == 2.0


def test_cli_topdown_says_when_up_was_estimated(tmp_path):
    d = make_room_map(tmp_path / "turned", rotation=rotation_about([0, 1, 0], 90.0), with_proposals=False)
    out = tmp_path / "map.png"
    proc = tagmap_cli("topdown", d, "-o", out)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "estimated" in line]
    assert len(lines) == 1 and "world up is unknown" in lines[0]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_topdown_errors_and_known_up(tmp_path, capsys):
    from tagmap.cli import main

    d = make_room_map(tmp_path / "room")
    assert main(["topdown", str(d), "--tag", "piano", "-o", str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err
    assert "--tag 'piano'" in err and "nearest tags" in err and not (tmp_path / "a.png").exists()
    assert main(["topdown", str(d), "-o", str(tmp_path / "a.jpg")]) == 2 and ".png" in capsys.readouterr().err
    assert main(["topdown", str(d), "--tag", "chair", "-o", str(tmp_path / "b.png")]) == 0
    assert "estimated" not in capsys.readouterr().err


def test_cli_topdown_draws_an_ask_path(tmp_path, capsys):
    d = make_room_map(tmp_path / "room")
    ask = tmp_path / "ask.json"
    ask.write_text(
        json.dumps(
            {
                "goal": {
                    "tag": "sofa",
                    "proposal_id": "sofa#0",
                    "box": list(PROPOSALS["sofa"][0][2]),
                    "votes": 5,
                    "point": [4.9, 1.5, 0.4],
                },
                "path": {"length_m": 2.0, "points": [[3, 2, 1.4], [4.9, 1.5, 0.4]]},
            }
        )
    )
    from tagmap.cli import main

    assert main(["topdown", str(d), "--path", str(ask), "-o", str(tmp_path / "p.png")]) == 0
    assert "1 boxes of 1 tags" in capsys.readouterr().err  # the goal's tag is drawn
    ask.write_text(json.dumps({"goal": {"box": [1, 2, 3]}, "path": None}))
    assert main(["topdown", str(d), "--path", str(ask), "-o", str(tmp_path / "q.png")]) == 2
    assert "goal.box must be 6 finite numbers" in capsys.readouterr().err


# --- evaluation plots --------------------------------------------------------------------------------------------
def test_byte_axis_labels():
    assert plotting.human_bytes(999) == "999 B"
    assert plotting.human_bytes(1000) == "1 kB"
    assert plotting.human_bytes(2.5e6) == "2.5 MB"
    plt = plotting._pyplot()
    fig, ax = plt.subplots()
    ax.plot([1, 2], [1e3, 1e9])
    ax.set_yscale("log")
    plotting.bytes_axis(ax.yaxis)
    fig.canvas.draw()
    labels = {t.get_text() for t in ax.get_yticklabels()}
    assert {"1 kB", "1 MB", "1 GB"} <= labels, labels
    plt.close(fig)


def test_memory_and_precision_recall_plots(tmp_path, monkeypatch):
    from tagmap.evaluation.memory import MemoryRow, plot_memory
    from tagmap.evaluation.report import plot_precision_recall

    figs = []
    real_save = plotting.save
    monkeypatch.setattr(
        plotting, "save", lambda fig, path: (fig.canvas.draw(), figs.append(fig), real_save(fig, path))[-1]
    )
    rows = [
        MemoryRow(f"s{i}", 10.0 * (i + 1), 10 ** (5 + i), 20, 100, 50, 30_000, 60_000, 10 ** (8 + i), 10 ** (6 + i))
        for i in range(3)
    ]
    assert plot_memory(rows, tmp_path / "m.png").stat().st_size > 5000
    ax = figs[-1].axes[0]
    assert "bytes" in ax.get_ylabel() and any(
        "MB" in t.get_text() or "GB" in t.get_text() for t in ax.get_yticklabels()
    )
    assert len(ax.get_legend().get_texts()) == 4
    report = {
        "kind": "objects",
        "thresholds_m": [0.5, 1.0],
        "precision": {"0.5": {"mean": 0.4, "per_class": {"bed": 0.4}}, "1.0": {"mean": 0.6, "per_class": {"bed": 0.6}}},
        "recall": {"0.5": {"mean": 0.3, "per_class": {"bed": 0.3}}, "1.0": {"mean": 0.7, "per_class": {"bed": 0.7}}},
        "paper_tag_map": {"precision": {"0.5": 0.39, "1.0": 0.46}, "recall": {"0.5": 0.42, "1.0": 0.65}},
    }
    assert plot_precision_recall(report, tmp_path / "pr.png").stat().st_size > 5000
    legend = [t.get_text() for t in figs[-1].axes[0].get_legend().get_texts()]
    assert {"precision (mean)", "recall (mean)", "precision, paper", "recall, paper"} <= set(legend), legend


def test_cli_topdown_without_tag_draws_the_most_seen_tags(tmp_path, capsys):
    """It drew "0 boxes of 0 tags"; now the best box of each of the most-seen tags, named."""
    from tagmap.cli import main

    d = make_room_map(tmp_path / "room")
    assert main(["topdown", str(d), "-o", str(tmp_path / "a.png")]) == 0
    err = capsys.readouterr().err
    # tags by kept viewpoints: sofa 7, chair 8, coffee table 8, window 4 (window has no proposals)
    assert "most-seen tags (chair, coffee table, sofa)" in err, err
    assert "wrote" in err and "3 boxes of 3 tags" in err
