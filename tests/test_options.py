"""The options objects: one typed source for the Luigi parameters, the CLI flags, luigi.cfg, the
docs' parameter table, the stage hashes and the manifest."""

from __future__ import annotations

import argparse
import json

import pytest

import pipeline
from pipeline.docs import generated_files
from tagmap.cli import build_parser
from tagmap.cli._options import add_options, options_from_args
from tagmap.errors import InputError, TagmapError
from tagmap.localization.options import LocalizationOptions
from tagmap.stages import STAGES, stage_hashes, upstream_closure
from tagmap.stages.options import (
    STAGE_OPTIONS,
    BuildOptions,
    DepthOptions,
    IngestOptions,
    PosesOptions,
    TaggingOptions,
    option_names,
)


def test_round_trip_and_unknown_keys():
    for cls in STAGE_OPTIONS.values():
        opts = cls()
        doc = json.loads(json.dumps(opts.to_dict()))
        assert cls.from_dict(doc) == opts
    with pytest.raises(InputError, match="unknown option 'voxel_size'"):
        LocalizationOptions.from_dict({"voxel_size": 0.3})
    assert LocalizationOptions.from_dict({"voxel_size": 0.3}, ignore_unknown=True) == LocalizationOptions()
    # text from a command line or a config file is parsed
    opts = TaggingOptions.from_dict({"crop_fractions": "0.05, 0.2", "batch_size": "4", "crop_ensemble": "false"})
    assert opts.crop_fractions == (0.05, 0.2) and opts.batch_size == 4 and opts.crop_ensemble is False


def test_validation_is_one_line_naming_the_flag_and_the_fix():
    cases = [
        (LocalizationOptions, {"voxel_size_m": 0}, "--voxel-size-m must be a positive number (got 0)"),
        (LocalizationOptions, {"levels": (0.5, 1.0)}, "--levels must be < 1"),
        (LocalizationOptions, {"levels": "a,b"}, "--levels 'a,b': expected comma-separated numbers"),
        (LocalizationOptions, {"top_k": 0}, "--top-k must be >= 1"),
        (PosesOptions, {"sfm_matching": "fast"}, "--sfm-matching 'fast' is unknown; pass one of auto, sequential"),
        (IngestOptions, {"input_format": "ply"}, "--input-format 'ply' is unknown; pass one of auto, 7scenes"),
        (IngestOptions, {"stride": 0}, "--stride must be >= 1"),
        (TaggingOptions, {"crop_fractions": (0.05, 0.6)}, "--crop-fractions must be < 0.5"),
        (TaggingOptions, {"batch_size": "many"}, "--batch-size 'many': batch_size expects a whole number"),
    ]
    for cls, values, message in cases:
        with pytest.raises(InputError) as err:
            cls(**values)
        assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_hash_dict_holds_the_significant_options_only():
    a = TaggingOptions()
    assert "tagger_threads" not in a.hash_dict()  # a run-only setting (docs/pipeline.md: out of the hashes)
    assert TaggingOptions(tagger_threads=1).hash_dict() == a.hash_dict()
    assert TaggingOptions(batch_size=4).hash_dict() != a.hash_dict()  # fixes chunk boundaries: stays in
    from tagmap.taggers import tagger_class

    versions = {name: tagger_class(name).version for name in ("labels", "efficientnet-lite0")}
    assert a.hash_dict()["tagger_implementation"] == versions  # "auto" may become either
    assert "tagger_threads" in a.to_dict() and "(not hashed)" in a.summary()


def test_tagging_hash_follows_the_implementation_version_and_the_registered_checkpoint(tmp_path, monkeypatch):
    from tagmap.stages import options as options_module
    from tagmap.taggers.labels import LabelsTagger

    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "a.txt").write_text("x")
    base = BuildOptions().stages()
    h0 = stage_hashes(scene, base)
    monkeypatch.setattr(LabelsTagger, "version", "99")
    options_module._implementation_versions.cache_clear()
    h1 = stage_hashes(scene, base)
    options_module._implementation_versions.cache_clear()
    assert sorted(s for s in STAGES if h0[s] != h1[s]) == ["export", "proposals", "tagging"]
    # RAM++ through a model registered with `tagmap models`: the record's sha256 is in the hash
    monkeypatch.setenv("TAGMAP_MODELS", str(tmp_path / "models"))
    ram = {**base, "tagging": TaggingOptions(tagger="ram_plus")}
    before = stage_hashes(scene, ram)["tagging"]
    from tagmap.models.registry import RECORD_FORMAT, write_record

    write_record("ram_plus_swin_large_14m", {"format": RECORD_FORMAT, "checkpoint": {"sha256": "ab" * 32}})
    assert TaggingOptions(tagger="ram_plus").hash_dict()["checkpoint_sha256"] == "ab" * 32
    after = stage_hashes(scene, ram)["tagging"]
    write_record("ram_plus_swin_large_14m", {"format": RECORD_FORMAT, "checkpoint": {"sha256": "cd" * 32}})
    assert len({before, after, stage_hashes(scene, ram)["tagging"]}) == 3


def test_far_cap_is_one_setting_for_two_stages():
    opts = BuildOptions.from_flat(far_cap_m=5.0)
    assert opts.depth.far_cap_m == opts.proposals.far_cap_m == 5.0
    with pytest.raises(InputError, match="far_cap_m differs"):
        BuildOptions(depth=DepthOptions(far_cap_m=5.0))
    with pytest.raises(InputError, match="unknown build option 'voxel_size'"):
        BuildOptions.from_flat(voxel_size=0.3)
    assert option_names().count("far_cap_m") == 1
    assert BuildOptions().replace(min_depth_m=0.8).depth.min_depth_m == 0.8


def test_luigi_parameters_are_generated_from_the_options():
    """Every option is a BuildTagMap parameter with the same default; each stage task declares its
    own stage's options and its upstream stages', nothing else."""
    task = pipeline.BuildTagMap(scene_dir="/s", out_dir="/o")
    for cls in STAGE_OPTIONS.values():
        for f in cls.option_fields():
            value = getattr(task, f.name)
            assert cls.option_field(f.name).coerce(value) == f.default, f.name
    params = dict(pipeline.BuildTagMap.get_params())
    assert params["tagger_threads"].significant is False and params["batch_size"].significant is True
    tasks = {
        "ingest": pipeline.Ingest,
        "poses": pipeline.Poses,
        "mesh": pipeline.Mesh,
        "depth": pipeline.Depth,
        "tagging": pipeline.Tagging,
        "export": pipeline.Export,
        "pose_graph": pipeline.PoseGraph,
        "proposals": pipeline.Proposals,
    }
    for stage, cls in tasks.items():
        # build_run: the build's identity in OUT's lock (not significant)
        expected = set(option_names(upstream_closure(stage))) | {"scene_dir", "out_dir", "build_run"}
        assert set(cls.get_param_names(include_significant=True)) == expected, stage
    # the old task name stays: same parameters and folder; the DAG runs the stage's own name
    assert pipeline.DepthFilter.get_param_names() == pipeline.Depth.get_param_names()
    assert pipeline.STAGE_TASKS["depth"] is pipeline.Depth and pipeline.DepthFilter.stage == "depth"
    # old option class names stay importable where they were
    from tagmap.sfm import SfmOptions as sfm_old
    from tagmap.stages.options import KeyframeOptions, KeyframesOptions, PosesOptions, SfmOptions

    assert SfmOptions is PosesOptions is sfm_old and KeyframeOptions is KeyframesOptions
    assert (
        "tagger" not in pipeline.Ingest.get_param_names()
        and "crop_ensemble" not in pipeline.PoseGraph.get_param_names()
    )


def test_a_tagger_flag_does_not_change_the_identity_of_ingest():
    a = pipeline.BuildTagMap(scene_dir="/s", out_dir="/o").requires()
    b = pipeline.BuildTagMap(scene_dir="/s", out_dir="/o", tagger="labels").requires()
    assert a["ingest"].task_id == b["ingest"].task_id and a["mesh"].task_id == b["mesh"].task_id
    assert a["tagging"].task_id != b["tagging"].task_id
    threads = pipeline.BuildTagMap(scene_dir="/s", out_dir="/o", tagger_threads=1).requires()
    assert threads["tagging"].task_id == a["tagging"].task_id  # run-only: not part of the identity


def test_luigi_cfg_and_the_docs_table_are_up_to_date():
    stale = [str(p) for p, text in generated_files().items() if p.read_text() != text]
    assert not stale, f"run `python -m pipeline.docs --write`: {stale}"


def test_cli_flags_use_the_pipeline_names_and_keep_old_spellings_hidden():
    parser = argparse.ArgumentParser()
    add_options(parser, LocalizationOptions)
    help_text = parser.format_help()
    assert "--voxel-size-m" in help_text and "--far-cap-m" in help_text and "--dbscan-eps-m" in help_text
    assert "--voxel-size " not in help_text and "--far-cap " not in help_text
    args = parser.parse_args(["--voxel-size", "0.3", "--far-cap", "5", "--levels", "0,0.5", "--top-k", "3"])
    opts = options_from_args(LocalizationOptions, args)
    assert opts == LocalizationOptions(voxel_size_m=0.3, far_cap_m=5.0, levels=(0.0, 0.5), top_k=3)
    assert options_from_args(LocalizationOptions, parser.parse_args([])) == LocalizationOptions()
    localize_help = build_parser()._subparsers._group_actions[0].choices["localize"].format_help()
    assert "--voxel-size-m" in localize_help and "--voxel-size " not in localize_help
    with pytest.raises(TagmapError, match="--dbscan-eps-m must be a positive number"):
        options_from_args(LocalizationOptions, parser.parse_args(["--dbscan-eps", "0"]))


# --- issue 19: the localization options in four groups, experimental modes hidden --------------------------
FLAT_LOCALIZATION_NAMES = {
    "voxel_size_m", "levels", "dbscan_eps_m", "dbscan_min_samples", "far_cap_m", "max_frustum_voxels",
    "weight_by_confidence", "top_k", "dbscan_eps_rule", "suppression", "explain_ratio", "peak_levels",
    "peak_min_level", "peak_min_prominence", "peak_extent", "region_tags", "region_suppression",
    "region_peak_extent", "region_levels", "region_score", "score", "ratio_prior", "ratio_shrink",
    "ratio_min_votes", "voting", "surface_front_m", "surface_back_m", "surface_holes", "surface_far",
    "box_margin_m",
}  # fmt: skip


def test_localization_options_are_grouped_and_keep_every_flat_name():
    from tagmap.localization.options import ClusteringOptions, PeakOptions, RegionOptions, VotingOptions

    assert LocalizationOptions.groups() == {
        "voxel_voting": VotingOptions,
        "clustering": ClusteringOptions,
        "peaks": PeakOptions,
        "regions": RegionOptions,
    }
    flat = {f.name for f in LocalizationOptions.option_fields()}
    assert flat == FLAT_LOCALIZATION_NAMES and set(LocalizationOptions().to_dict()) == flat
    assert {f.group for f in LocalizationOptions.option_fields()} == set(LocalizationOptions.groups())
    # flat and nested spellings are the same options
    a = LocalizationOptions(voxel_size_m=0.1, peak_extent=0.5, region_tags="none", suppression="contain")
    b = LocalizationOptions(
        voxel_voting=VotingOptions(voxel_size_m=0.1),
        peaks=PeakOptions(peak_extent=0.5),
        regions=RegionOptions(region_tags="none"),
        clustering=ClusteringOptions(suppression="contain"),
    )
    assert a == b and hash(a) == hash(b) and a.voxel_size_m == a.voxel_voting.voxel_size_m == 0.1
    assert a.peak_extent == a.peaks.peak_extent == 0.5
    assert LocalizationOptions(peaks=PeakOptions(peak_extent=0.5), peak_extent=0.25).peak_extent == 0.25  # flat wins
    c = a.replace(top_k=3, dbscan_eps_m=0.3)
    assert (c.top_k, c.dbscan_eps_m, c.voxel_size_m, c.peak_extent) == (3, 0.3, 0.1, 0.5)
    assert LocalizationOptions.from_dict(a.to_dict()) == a
    assert "[peaks]" in a.summary() and "peak_extent" in a.summary()
    with pytest.raises(TypeError, match="unexpected keyword argument 'voxel_size'"):
        LocalizationOptions(voxel_size=0.3)
    with pytest.raises(TypeError, match="peaks must be a PeakOptions"):
        LocalizationOptions(peaks=RegionOptions())
    with pytest.raises(InputError, match="--levels must list at least one level"):
        LocalizationOptions(levels=())
    # a BuildOptions of flat names reaches the groups (far_cap_m: one setting of two stages)
    assert BuildOptions.from_flat(far_cap_m=5.0, peak_levels=12).proposals.peaks.peak_levels == 12


def test_grouping_leaves_the_stage_hash_unchanged(monkeypatch):
    # the stage hashes of main before the grouping, at stage format 4 (the grouping alone made no
    # OUT rebuild its proposals; format 5 rebuilds them once for the keyframes)
    import tagmap.mapdir.hashing
    from tagmap.mapdir.hashing import config_hash

    monkeypatch.setattr(tagmap.mapdir.hashing, "STAGE_FORMAT_VERSION", 4)

    expected = {
        "default": (LocalizationOptions(), "1aa7af2b4b7d"),
        "paper": (LocalizationOptions.preset("paper"), "0a8b55b81ed5"),
        "mixed": (LocalizationOptions(voting="surface", score="ratio", top_k=3), "f3be387e43f9"),
    }
    for name, (opts, digest) in expected.items():
        assert config_hash("proposals", opts.hash_dict()) == digest, name


def test_help_hides_experimental_modes_that_stay_accepted(capsys):
    parser = argparse.ArgumentParser()
    add_options(parser, LocalizationOptions)
    text = parser.format_help()
    for hidden in ("--explain-ratio", "--weight-by-confidence", "--box-margin-m", "explain", "experimental"):
        assert hidden not in text, hidden
    assert "--top-k" in text  # an ablation that did not lose: listed
    assert "{peaks,contain}" in text and "{default,paper}" in text
    for title in ("voxel voting:", "clustering:", "peaks:", "regions:"):
        assert title in text
    flags = ["--suppression", "explain", "--explain-ratio", "0.3", "--weight-by-confidence", "--top-k", "3"]
    flags += ["--box-margin-m", "0.1", "--region-suppression", "none", "--preset", "experimental"]
    opts = options_from_args(LocalizationOptions, parser.parse_args(flags))
    assert opts == LocalizationOptions(
        suppression="explain",
        explain_ratio=0.3,
        weight_by_confidence=True,
        top_k=3,
        box_margin_m=0.1,
        region_suppression="none",
    )
    assert {f.name for f in opts.experimental_in_use()} == {
        "suppression",
        "explain_ratio",
        "weight_by_confidence",
        "box_margin_m",
        "region_suppression",
    }
    assert (
        LocalizationOptions().experimental_in_use() == []
        and LocalizationOptions.preset("paper").experimental_in_use() == []
    )
    assert LocalizationOptions.preset("experimental") == LocalizationOptions()
    with pytest.raises(InputError, match=r"--preset 'x' is unknown; pass one of default, paper$"):
        LocalizationOptions.preset("x")
    # luigi.cfg and docs/pipeline.md mark them (the full reference lists every option)
    cfg = generated_files()[pipeline.docs.LUIGI_CFG]
    assert (
        "# box_margin_m: grow every proposal box by this many metres on each side (the paper: 0) (experimental" in cfg
    )


def test_localize_notes_an_experimental_flag_unless_the_preset_names_it(tmp_path, capsys):
    from tagmap.mapdir import artifacts
    from tests.test_cli_core import small_map

    d = tmp_path / "map"
    artifacts.save_map(d, small_map(), artifacts.build_manifest())
    localize_help = build_parser()._subparsers._group_actions[0].choices["localize"].format_help()
    assert "--weight-by-confidence" not in localize_help and "--voting {frustum,surface}" in localize_help
    assert main_cli(["localize", str(d), "mug", "--recompute", "--weight-by-confidence", "--json"]) == 0
    err = capsys.readouterr().err
    assert "tagmap: note: --weight-by-confidence true: experimental" in err and "Experimental modes" in err
    assert (
        main_cli(["localize", str(d), "mug", "--recompute", "--weight-by-confidence", "--preset", "experimental"]) == 0
    )
    assert "note" not in capsys.readouterr().err
    assert main_cli(["localize", str(d), "mug", "--recompute", "--voting", "surface"]) == 0
    assert "note" not in capsys.readouterr().err  # a listed option, not an experimental one


def main_cli(argv):
    from tagmap.cli import main

    return main(argv)
