"""The whole evaluation on a small procedural apartment with noise-free label tags: map built
without Luigi, `tagmap evaluate` through the CLI, report files, and answers that must change when
the proposals are wrong."""

from __future__ import annotations

import json

import pyarrow as pa
import pytest

from tagmap.cli import main
from tagmap.scenes.scene_folder import read_scene_folder


@pytest.fixture(scope="module")
def scene_and_map(tmp_path_factory):
    from tagmap.evaluation.mapping import build_evaluation_map, map_options
    from tagmap.scenes.procedural import generate_scene

    root = tmp_path_factory.mktemp("e2e")
    scene = generate_scene(root / "scene", seed=3, n_rooms=2, n_frames=20, width=160, height=120, progress=False)
    map_dir = root / "map"
    # without the crop ensemble (the pipeline's default is on): every labelled class gets tagged
    tm, proposals = build_evaluation_map(scene, map_dir, map_options(crop_ensemble=False)[0])
    return scene, map_dir, tm, proposals


def test_evaluate_cli_writes_report_json_markdown_and_plot(scene_and_map, tmp_path):
    scene, map_dir, tm, proposals = scene_and_map
    assert (map_dir / "proposals.parquet").is_file() and proposals.num_rows > 0
    rc = main(["evaluate", str(map_dir), "--gt", str(scene), "--kind", "objects", "--out", str(tmp_path / "rep")])
    assert rc == 0
    report = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert set(report["precision"]) == {"0.1", "0.5", "1.0", "2.0"} == set(report["recall"])
    for metric in ("precision", "recall"):
        for entry in report[metric].values():
            assert set(entry) == {"mean", "per_class"}
    assert report["skipped_proposals"] >= 0 and report["skipped_labels"] >= 0
    # noise-free tags: every labelled class was tagged, so recall has an entry per class
    classes = {i.class_name for i in read_scene_folder(scene).instances if i.kind == "object"}
    assert set(report["recall"]["1.0"]["per_class"]) == classes
    # precision and recall grow with the threshold
    for metric in ("precision", "recall"):
        means = [report[metric][t]["mean"] for t in ("0.1", "0.5", "1.0", "2.0")]
        assert means == sorted(means)
    assert report["recall"]["2.0"]["mean"] >= 0.8
    assert report["precision"]["2.0"]["mean"] >= 0.7
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| Object Precision-Recall | P@0.1 m |" in md and "Tag Map, paper (RAM, Matterport3D)" in md
    assert (tmp_path / "rep" / "precision_recall.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_regions_are_evaluated_from_room_labels(scene_and_map, tmp_path):
    scene, map_dir, _, _ = scene_and_map
    assert main(["evaluate", str(map_dir), "--gt", str(scene), "--kind", "regions", "--out", str(tmp_path / "r")]) == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert set(report["precision"]) == {"0.5", "1.0", "2.0", "3.0"}
    assert report["counts"]["instances"] == 2  # two rooms
    assert report["precision"]["3.0"]["mean"] >= 0.5


def _shifted(proposals: pa.Table, dx: float) -> pa.Table:
    cols = {name: proposals.column(name) for name in proposals.column_names}
    for c in ("xmin", "xmax"):
        cols[c] = pa.array(proposals.column(c).to_numpy() + dx)
    return pa.table(cols)


def test_wrong_proposals_score_worse(scene_and_map):
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.metrics import precision_recall
    from tagmap.evaluation.scene_eval import evaluate_scene

    scene, _, _, proposals = scene_and_map
    gt = load_ground_truth(scene)
    good = precision_recall(evaluate_scene(gt, proposals, "objects").per_class, [1.0])
    # the same boxes with their tags rotated among proposals: right places, wrong classes
    tags = proposals.column("tag").to_pylist()
    uniq = sorted(set(tags))
    rot = {t: uniq[(i + 1) % len(uniq)] for i, t in enumerate(uniq)}
    swapped = proposals.set_column(proposals.column_names.index("tag"), "tag", pa.array([rot[t] for t in tags]))
    bad = precision_recall(evaluate_scene(gt, swapped, "objects").per_class, [1.0])
    assert bad["precision"]["1.0"]["mean"] < good["precision"]["1.0"]["mean"] - 0.2
    # boxes moved 100 m away get no grid node: all skipped, and every instance misses
    far = evaluate_scene(gt, _shifted(proposals, 100.0), "objects", protocol="tagmap")
    pr = precision_recall(far.per_class, [2.0])
    assert pr["counts"]["skipped_proposals"] == pr["counts"]["proposals"] > 0
    assert pr["precision"]["2.0"]["mean"] is None and pr["recall"]["2.0"]["mean"] == 0.0
    # under the authors' protocol a class whose proposals have no node drops out of recall too
    far_a = evaluate_scene(gt, _shifted(proposals, 100.0), "objects", protocol="authors")
    pr_a = precision_recall(far_a.per_class, [2.0])
    assert pr_a["counts"]["skipped_proposals"] == pr_a["counts"]["proposals"] > 0
    assert pr_a["precision"]["2.0"]["mean"] is None and pr_a["recall"]["2.0"]["mean"] is None


def test_user_errors_exit_2(scene_and_map, shared_data, tmp_path, capsys):
    _, map_dir, _, _ = scene_and_map
    prefix = shared_data / "scannet_scene0000_00_mmdet3d" / "instance_data" / "scene0000_00"
    assert main(["evaluate", str(map_dir), "--gt", str(prefix), "--kind", "regions"]) == 2
    assert "has no region labels" in capsys.readouterr().err
    assert main(["evaluate", str(map_dir), "--gt", str(tmp_path / "missing")]) == 2
    assert main(["evaluate", str(tmp_path / "no_map"), "--gt", str(prefix)]) == 2


def test_memory_formulas_and_tag_map_bytes(scene_and_map, tmp_path):
    from tagmap.evaluation.memory import compare_scenes, openmask3d_bytes, openscene_bytes, tag_map_memory_bytes

    assert openscene_bytes(1000) == 1000 * 768 * 2
    assert openmask3d_bytes(1000, 3) == 3 * (768 * 2 + 125)
    scene, map_dir, tm, _ = scene_and_map
    mem = tag_map_memory_bytes(tm)
    assert mem > tm.n_pairs * 8  # at least the (row, confidence) pairs
    from tagmap.evaluation.mapping import load_frames, map_options, tag_frames

    rows = compare_scenes([scene], tmp_path / "mem", progress=False)
    (row,) = rows
    # `tagmap memory` builds with the pipeline's defaults (crop ensemble on)
    assert row.n_viewpoints == 20 and row.n_tags == len(tag_frames(load_frames(scene), scene, map_options()[0]))
    assert row.openscene_bytes > 100 * row.tag_map_memory_bytes  # orders of magnitude apart
    assert row.scene_volume_m3 > 1.0
    assert {p.name for p in (tmp_path / "mem").iterdir()} >= {"memory.json", "memory.md", "memory.png", "maps"}


def test_ablation_variants_change_the_map(scene_and_map, tmp_path):
    from tagmap.evaluation.ablations import Variant, run_ablations
    from tagmap.evaluation.mapping import map_options
    from tagmap.localization import LocalizationOptions

    scene, _, _, _ = scene_and_map
    variants = [
        Variant("full"),
        Variant("top-1", params=LocalizationOptions(top_k=1)),
        # the former MapOptions names are aliases of the pipeline's (labels_false_positive_rate ...)
        Variant("noisy", map_options(crop_ensemble=False, false_positive_rate=0.3, seed=1)[0]),
    ]
    res = run_ablations([scene], variants, tmp_path / "abl", progress=False)
    objs = {name: v["objects"] for name, v in res["variants"].items()}
    # many false-positive tags: proposals for classes whose instances are elsewhere
    assert objs["noisy"]["counts"]["proposals"] > objs["full"]["counts"]["proposals"]
    assert objs["noisy"]["precision"]["1.0"]["mean"] < objs["full"]["precision"]["1.0"]["mean"]
    assert "| top-1 |" in (tmp_path / "abl" / "ablations.md").read_text()


def test_box_file_ground_truth_matches_the_scene_folder(scene_and_map, tmp_path):
    import shutil

    from tagmap.errors import InputError
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.metrics import precision_recall
    from tagmap.evaluation.scene_eval import evaluate_scene

    scene, _, _, proposals = scene_and_map
    sf = read_scene_folder(scene)
    shutil.copy(scene / "mesh.ply", tmp_path / "scene_mesh.ply")
    doc = {
        "format": "tagmap-gt-boxes",
        "version": 1,
        "mesh": "scene_mesh.ply",
        "instances": [{"class": i.class_name, "kind": i.kind, "box": list(i.box)} for i in sf.instances],
        "within": [[a - 0.05 for a in r.box[:3]] + [b + 0.05 for b in r.box[3:]] for r in sf.rooms],
    }
    (tmp_path / "gt.json").write_text(json.dumps(doc))
    from_file = load_ground_truth(tmp_path / "gt.json")
    from_folder = load_ground_truth(scene)
    for kind in ("objects", "regions"):
        a = precision_recall(evaluate_scene(from_file, proposals, kind).per_class, [1.0])
        b = precision_recall(evaluate_scene(from_folder, proposals, kind).per_class, [1.0])
        assert a["precision"] == b["precision"] and a["recall"] == b["recall"]
    doc["instances"][0]["box"] = [1, 1, 1, 0, 0, 0]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="bad box"):
        load_ground_truth(tmp_path / "bad.json")


def test_the_evaluation_builds_with_the_pipelines_options_and_crop_noise(scene_and_map):
    from tagmap.evaluation import mapping
    from tagmap.evaluation.mapping import load_frames, map_options, tag_frames
    from tagmap.stages.options import BuildOptions

    assert mapping.build_map is mapping.build_evaluation_map  # the name before issue 19
    scene, _, _, _ = scene_and_map
    options, inputs = map_options()
    # the pipeline's defaults (crop ensemble on, keyframes auto, depth filter 0.6 m), the labels tagger
    assert options == BuildOptions.from_flat(tagger="labels") and not inputs.hide_rooms
    assert map_options(false_positive_rate=0.1, keyframes=False)[0].flat() == {
        **options.flat(),
        "labels_false_positive_rate": 0.1,
        "keyframes": "false",
    }
    frames = load_frames(scene)
    noisy = dict(labels_false_positive_rate=0.3, labels_seed=2)
    plain = tag_frames(frames, scene, map_options(crop_ensemble=False, **noisy)[0]).n_pairs
    own_noise = tag_frames(frames, scene, map_options(**noisy)[0]).n_pairs
    clean = tag_frames(frames, scene, options).n_pairs
    # the pipeline's crop ensemble gives each crop its own noise: a false positive survives only
    # if both crops draw it too (0.3 ** 2 of them)
    assert plain - clean > 20 and own_noise - clean < 0.3 * (plain - clean)


def test_evaluate_names_its_protocol_and_every_constant(scene_and_map, tmp_path, capsys):
    from tagmap.evaluation.protocol import AUTHORS, TAGMAP

    scene, map_dir, _, _ = scene_and_map
    assert main(["evaluate", str(map_dir), "--gt", str(scene)]) == 0  # default: authors, default folder
    report = json.loads((map_dir / "evaluation-objects-authors" / "report.json").read_text())
    assert report["protocol"]["name"] == "authors" and report["protocol"]["constants"] == AUTHORS.constants()
    md = (map_dir / "evaluation-objects-authors" / "report.md").read_text()
    assert "Protocol `authors`: spacing_m=0.5, lattice_origin=min_corner" in md and "connectivity=6" in md
    assert "Protocol `authors`" in capsys.readouterr().out
    assert (
        main(["evaluate", str(map_dir), "--gt", str(scene), "--protocol", "tagmap", "--out", str(tmp_path / "t")]) == 0
    )
    tagmap_report = json.loads((tmp_path / "t" / "report.json").read_text())
    assert tagmap_report["protocol"]["constants"] == TAGMAP.constants() and tagmap_report["protocol"]["overrides"] == {}
    assert tagmap_report["precision"] != report["precision"] or tagmap_report["recall"] != report["recall"]
    assert (
        main(
            [
                "evaluate",
                str(map_dir),
                "--gt",
                str(scene),
                "--protocol-option",
                "connectivity=26",
                "--protocol-option",
                "threshold_comparison=<=",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    over = json.loads((tmp_path / "o" / "report.json").read_text())["protocol"]
    assert over["name"] == "authors+connectivity=26,threshold_comparison=<="
    assert over["overrides"] == {"connectivity": 26, "threshold_comparison": "<="}
    capsys.readouterr()
    assert main(["evaluate", str(map_dir), "--gt", str(scene), "--protocol-option", "neighbours=26"]) == 2
    assert "unknown option 'neighbours'" in capsys.readouterr().err
    assert main(["evaluate", str(map_dir), "--gt", str(scene), "--protocol-option", "connectivity=8"]) == 2
    assert "connectivity=8: choose one of 6, 26" in capsys.readouterr().err


def test_a_class_without_proposals_drops_out_or_counts_zero(scene_and_map):
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.metrics import precision_recall
    from tagmap.evaluation.scene_eval import evaluate_scene

    scene, _, _, proposals = scene_and_map
    gt = load_ground_truth(scene)
    tags = proposals.column("tag").to_pylist()
    gone = sorted(set(tags) & set(gt.classes("objects")))[0]
    kept = proposals.filter(pa.array([t != gone for t in tags]))
    for protocol in ("authors", "tagmap"):
        full = precision_recall(evaluate_scene(gt, proposals, "objects", protocol=protocol).per_class, [2.0])
        less = precision_recall(evaluate_scene(gt, kept, "objects", protocol=protocol).per_class, [2.0])
        assert gone in full["recall"]["2.0"]["per_class"] and gone in full["precision"]["2.0"]["per_class"]
        assert gone not in less["precision"]["2.0"]["per_class"]
        if protocol == "tagmap":
            assert less["recall"]["2.0"]["per_class"][gone] == 0.0
        else:
            assert gone not in less["recall"]["2.0"]["per_class"]
        others = {c: v for c, v in full["recall"]["2.0"]["per_class"].items() if c != gone}
        assert {c: v for c, v in less["recall"]["2.0"]["per_class"].items() if c != gone} == others
