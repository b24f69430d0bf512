"""RAM / RAM++ in plain torch, checked against the upstream reference data (shared/data/ram-reference).

- Full size: the models built on the meta device have exactly the tagging-path keys, shapes and
  dtypes of upstream's state dict (the TSVs), and a full-size key set loads strictly with the
  captioning parts ignored by name.
- Tiny checkpoints: strict load, logits within 1e-5 of upstream's (float32 and float64 runs),
  intermediates within 1e-5, tag strings exactly equal, from the stored pixel_values, from the
  stored RGB arrays and from the photo files themselves.
- Safety: a pickled checkpoint that needs full unpickling is refused with the conversion command,
  and ``tagmap convert-ram-checkpoint --trust-checkpoint`` turns it into a weights-only file.
"""

from __future__ import annotations

import argparse
import csv
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from tagmap.cli import main as tagmap_main
from tagmap.errors import InputError, TagmapError
from tagmap.imaging import load_rgb
from tagmap.taggers.base import Tagger, TaggerInput
from tagmap.taggers.ram import RamPlusTagger, RamTagger, UnsafeCheckpointError
from tagmap.taggers.ram.checkpoint import load_into_model
from tagmap.taggers.ram.model import RamArchitecture, RamModel
from tagmap.taggers.ram.swin import relative_position_index, shift_attention_mask
from tagmap.taggers.ram.tagger import preprocess_batch

LOGIT_TOLERANCE = 1e-5
MODELS = {"ram": (RamTagger, "tiny_ram"), "ram_plus": (RamPlusTagger, "tiny_ram_plus")}


@pytest.fixture(scope="session")
def ram_reference(shared_data) -> Path:
    return shared_data / "ram-reference"


@pytest.fixture(scope="session")
def tiny(ram_reference):
    """Per model name: (tagger built from the tiny checkpoint + config, reference npz)."""
    built = {}
    for name, (cls, stem) in MODELS.items():
        tagger = cls(checkpoint=ram_reference / f"{stem}.pth", model_config=ram_reference / f"{stem}_config.json")
        built[name] = (tagger, dict(np.load(ram_reference / f"{stem}_io.npz")))
    return built


def _tsv_tagging_layout(path: Path) -> tuple[dict[str, tuple[tuple[int, ...], str]], list[dict]]:
    rows = list(csv.DictReader(path.open(encoding="utf-8"), delimiter="\t"))
    layout = {
        row["key"]: (() if row["shape"] == "scalar" else tuple(int(s) for s in row["shape"].split("x")), row["dtype"])
        for row in rows
        if row["used_by_generate_tag"] == "yes"
    }
    return layout, rows


def _meta_model(plus: bool) -> RamModel:
    with torch.device("meta"):
        return RamModel(RamArchitecture.full_size(num_tags=4585, plus=plus))


# ---------------------------------------------------------------- full-size layout


@pytest.mark.parametrize("plus, tsv", [(False, "ram_swin_l_384"), (True, "ram_plus_swin_l_384")])
def test_full_size_model_has_exactly_the_upstream_tagging_keys(ram_reference, plus, tsv):
    layout, rows = _tsv_tagging_layout(ram_reference / f"full_size_state_dict_{tsv}.tsv")
    model = _meta_model(plus)
    built = {k: (tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in model.state_dict().items()}
    assert set(built) - set(layout) == set(), "keys the upstream model does not have"
    assert set(layout) - set(built) == set(), "upstream tagging keys this model lacks"
    assert built == layout
    # Every key not on the tagging path is a captioning part, ignored by name.
    others = [row["key"] for row in rows if row["used_by_generate_tag"] != "yes"]
    assert all(key.startswith(("tag_encoder.", "text_decoder.")) for key in others)
    assert len(others) == (641 if not plus else 0)
    # The Swin-L 384 geometry: 145 image tokens of width 1536.
    assert model.architecture.image_size == 384 and model.visual_encoder.config.num_features == 1536


@pytest.mark.parametrize("plus, tsv", [(False, "ram_swin_l_384"), (True, "ram_plus_swin_l_384")])
def test_full_size_key_set_loads_strictly_and_ignores_captioning(ram_reference, plus, tsv):
    """A full-size state dict with upstream's complete key set (meta tensors, no 2 GB of data)."""
    _, rows = _tsv_tagging_layout(ram_reference / f"full_size_state_dict_{tsv}.tsv")
    state_dict = {
        row["key"]: torch.empty(
            () if row["shape"] == "scalar" else tuple(int(s) for s in row["shape"].split("x")),
            dtype=getattr(torch, row["dtype"]),
            device="meta",
        )
        for row in rows
        # Swin buffers are compared by value in the tiny tests; captioning buffers are ignored.
        if row["kind"] == "param" or row["group"].startswith("captioning")
    }
    model = _meta_model(plus)
    report = load_into_model(model, state_dict, "full-size layout")
    assert set(report.consumed) == {name for name, _ in model.named_parameters()}
    captioning = {row["key"] for row in rows if row["group"].startswith("captioning")}
    assert set(report.ignored_captioning) == captioning and len(captioning) == (641 if not plus else 0)
    assert len(report.consumed) + len(report.ignored_captioning) == len(state_dict)

    # Renamed legacy head keys load too; a missing or reshaped key is an error naming it.
    legacy = {k.replace("tagging_head", "vision_multi"): v for k, v in state_dict.items()}
    assert len(load_into_model(_meta_model(plus), legacy, "legacy").renamed) == 32
    missing = dict(state_dict)
    del missing["fc.bias"]
    with pytest.raises(InputError, match=r"missing keys \(e\.g\. fc\.bias\)"):
        load_into_model(_meta_model(plus), missing, "x.pth")
    reshaped = dict(state_dict)
    reshaped["image_proj.weight"] = torch.empty(512, 1024, device="meta")
    with pytest.raises(InputError, match=r"image_proj\.weight \(512, 1024\) vs model \(512, 1536\)"):
        load_into_model(_meta_model(plus), reshaped, "x.pth")
    extra = dict(state_dict)
    extra["visual_encoder.head.weight"] = torch.empty(3, device="meta")
    with pytest.raises(InputError, match="unexpected keys"):
        load_into_model(_meta_model(plus), extra, "x.pth")


# ---------------------------------------------------------------- Swin geometry by hand


def test_relative_position_index_and_shift_mask_by_hand(ram_reference):
    # Window 2: tokens (0,0),(0,1),(1,0),(1,1); row = (dy+1)*3 + (dx+1).
    expected = torch.tensor([[4, 3, 1, 0], [5, 4, 2, 1], [7, 6, 4, 3], [8, 7, 5, 4]])
    assert torch.equal(relative_position_index(2), expected)
    # 4x4 map, window 2, shift 1: regions rows/cols [0,2), [2,3), [3,4). Window 0 lies in one
    # region (no mask); window 3 (bottom right) mixes four regions: only diagonal pairs are 0.
    mask = shift_attention_mask(4, 4, 2, 1)
    assert mask.shape == (4, 4, 4)
    assert torch.equal(mask[0], torch.zeros(4, 4))
    assert torch.equal(mask[3], torch.where(torch.eye(4, dtype=torch.bool), 0.0, -100.0))
    # Window 1 (top right): columns 2 and 3 are different regions, rows the same.
    same = torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1]], dtype=torch.bool)
    assert torch.equal(mask[1], torch.where(same, 0.0, -100.0))
    # The full-size geometry (96x96 map, window 12, shift 6) against upstream's buffer layout.
    assert shift_attention_mask(96, 96, 12, 6).shape == (64, 144, 144)
    # The computed buffers equal the ones upstream stored in the tiny checkpoint.
    stored = torch.load(ram_reference / "tiny_ram.pth", weights_only=True)["model"]
    assert torch.equal(
        stored["visual_encoder.layers.0.blocks.0.attn.relative_position_index"], relative_position_index(7)
    )
    assert torch.equal(stored["visual_encoder.layers.0.blocks.1.attn_mask"], shift_attention_mask(56, 56, 7, 3))


# ---------------------------------------------------------------- tiny checkpoints vs reference


@pytest.mark.parametrize("name", list(MODELS))
def test_tiny_checkpoint_loads_strictly(tiny, ram_reference, name):
    tagger, _ = tiny[name]
    stored = torch.load(ram_reference / f"{MODELS[name][1]}.pth", weights_only=True)["model"]
    report = tagger.load_report
    params = {k for k, _ in tagger.model.named_parameters()}
    assert set(report.consumed) == params  # none of the model's keys missing
    captioning = {k for k in stored if k.startswith(("tag_encoder.", "text_decoder."))}
    assert set(report.ignored_captioning) == captioning
    assert len(captioning) == (173 if name == "ram" else 0)
    assert len(report.checked_buffers) == 14  # 10 relative position indices + 4 shift masks
    # Every checkpoint key was consumed, compared or ignored by name.
    assert len(report.consumed) + len(report.checked_buffers) + len(captioning) == len(stored)
    assert isinstance(tagger, Tagger) and tagger.tagger_id == f"{name}@1"
    assert tagger.vocabulary == list(tiny[name][1]["tag_list"])


@pytest.mark.parametrize("name", list(MODELS))
def test_tiny_logits_and_intermediates_match_upstream(tiny, name):
    tagger, ref = tiny[name]
    recorded: dict[str, torch.Tensor] = {}
    hooks = [
        tagger.model.visual_encoder.patch_embed.register_forward_hook(
            lambda _m, _i, out: recorded.__setitem__("swin_patch_embed_out", out)
        )
    ]
    for index, stage in enumerate(tagger.model.visual_encoder.layers):
        hooks.append(
            stage.register_forward_hook(
                lambda _m, _i, out, index=index: recorded.__setitem__(f"swin_layers{index}_out", out)
            )
        )
    hooks.append(
        tagger.model.visual_encoder.norm.register_forward_hook(
            lambda _m, _i, out: recorded.__setitem__("swin_final_norm_out", out)
        )
    )
    intermediates: dict[str, torch.Tensor] = {}
    try:
        with torch.inference_mode():
            logits = tagger.model.forward_logits(torch.from_numpy(ref["pixel_values"]), intermediates)
    finally:
        for hook in hooks:
            hook.remove()
    logits = logits.numpy()
    assert np.abs(logits - ref["logits"]).max() <= LOGIT_TOLERANCE
    assert np.abs(logits - ref["logits_float64"]).max() <= LOGIT_TOLERANCE
    for key, value in intermediates.items():
        expected = ref[key]
        value = value.numpy()
        if value.shape != expected.shape:  # RAM's label queries are the same for every image
            value = value[0]
        assert np.abs(value - expected).max() <= LOGIT_TOLERANCE, key
    for key, value in recorded.items():  # Swin stages, image 0 only
        assert np.abs(value[:1].numpy() - ref[f"{key}_image0"]).max() <= LOGIT_TOLERANCE, key
    # One image at a time gives the same logits (fixed batch boundaries are not needed for exactness).
    single = np.concatenate(
        [tagger.forward_logits(torch.from_numpy(ref["pixel_values"][i : i + 1])).numpy() for i in range(4)]
    )
    assert np.abs(single - ref["logits_batch1"]).max() <= LOGIT_TOLERANCE


@pytest.mark.parametrize("name", list(MODELS))
def test_tiny_tags_match_upstream_from_pixels_arrays_and_photos(tiny, shared_data, name):
    tagger, ref = tiny[name]
    # 1. From the stored pixel_values.
    tags_from_pixels = tagger.tags_from_logits(tagger.forward_logits(torch.from_numpy(ref["pixel_values"])))
    assert [" | ".join(t for t, _ in row) for row in tags_from_pixels] == list(ref["tags"])
    probs = ref["probs"]
    for row, (prob_row, fired_row) in enumerate(zip(probs, ref["fired"])):
        confidences = dict(tags_from_pixels[row])
        assert len(confidences) == int(fired_row.sum())
        for index in np.flatnonzero(fired_row):
            assert abs(confidences[ref["tag_list"][index]] - prob_row[index]) <= 1e-6

    # 2. From the stored RGB arrays, through the tagger's own preprocessing.
    arrays = [ref[f"image_{i}"] for i in range(4)]
    assert torch.equal(preprocess_batch(arrays, 224), torch.from_numpy(ref["pixel_values"]))
    tags_from_arrays = tagger.tag_batch([TaggerInput(image=a) for a in arrays])
    assert [" | ".join(t for t, _ in row) for row in tags_from_arrays] == list(ref["tags"])

    # 3. From the photo files, decoded by the project's image loader (what `tagmap tag` reads).
    photos = [
        load_rgb(shared_data / "7scenes_redkitchen_tsdf_subset" / "frames" / "frame-000000.color.jpg"),
        load_rgb(shared_data / "coral-tflite" / "images" / "grace_hopper.bmp"),
        load_rgb(shared_data / "coral-tflite" / "images" / "hot_dog.jpg"),
        load_rgb(shared_data / "coral-tflite" / "images" / "pets.jpg")[100:260, 150:350],
    ]
    for photo, array in zip(photos, arrays):
        np.testing.assert_array_equal(photo, array)  # Pillow 13.0.0 decodes as the reference did
    tagger.batch_size = 3  # batches of 3 + 1: chunking does not change the results
    try:
        tags_from_photos = tagger.tag_batch([TaggerInput(image=p, path=f"photo{i}") for i, p in enumerate(photos)])
    finally:
        tagger.batch_size = 8
    # Same tags; confidences equal to float32 noise (RAM++'s batched einsum differs by ~1e-7).
    assert [[t for t, _ in row] for row in tags_from_photos] == [[t for t, _ in row] for row in tags_from_arrays]
    for row_photos, row_arrays in zip(tags_from_photos, tags_from_arrays):
        assert np.abs(np.array([c for _, c in row_photos]) - [c for _, c in row_arrays]).max() <= 1e-6


def test_threshold_is_strict_and_per_tag(tiny):
    tagger, ref = tiny["ram"]
    logits = torch.from_numpy(ref["logits"][:1])
    saved = tagger.thresholds
    try:
        tagger.thresholds = torch.sigmoid(logits[0])  # prob == threshold: does not fire
        assert tagger.tags_from_logits(logits) == [[]]
        tagger.thresholds = torch.nextafter(torch.sigmoid(logits[0]), torch.tensor(0.0))
        assert len(tagger.tags_from_logits(logits)[0]) == len(tagger.tags)
    finally:
        tagger.thresholds = saved
    # With one threshold of 0.68 for every tag the decisions differ from the per-tag ones.
    assert not np.array_equal(ref["probs"] > 0.68, ref["fired"])


def test_tag_list_and_thresholds_from_files_override_the_config(ram_reference, shared_data, tmp_path, caplog):
    vocabulary = shared_data / "ram-vocabulary"
    tags = (vocabulary / "ram_tag_list.txt").read_text(encoding="utf-8").splitlines()[:64]
    thresholds = (vocabulary / "ram_tag_list_threshold.txt").read_text(encoding="utf-8").splitlines()[:64]
    (tmp_path / "tags.txt").write_text("\n".join(tags), encoding="utf-8")
    (tmp_path / "thr.txt").write_text("\n".join(thresholds), encoding="utf-8")
    with caplog.at_level(logging.INFO, logger="tagmap.taggers.ram"):
        tagger = RamTagger(
            checkpoint=ram_reference / "tiny_ram.pth",
            model_config=ram_reference / "tiny_ram_config.json",
            tag_list=tmp_path / "tags.txt",
            thresholds=tmp_path / "thr.txt",
        )
    ref = np.load(ram_reference / "tiny_ram_io.npz")
    assert tagger.vocabulary == list(ref["tag_list"])
    np.testing.assert_array_equal(tagger.thresholds.numpy(), ref["thresholds"])
    # The captioning parts are reported once, as one line.
    captioning_lines = [r.getMessage() for r in caplog.records if "captioning" in r.getMessage()]
    assert len(captioning_lines) == 1 and "173 captioning tensors" in captioning_lines[0]

    # A tag list that does not fit the checkpoint is refused, naming the file.
    (tmp_path / "short.txt").write_text("\n".join(tags[:10]), encoding="utf-8")
    with pytest.raises(InputError, match="short.txt: 10 tags"):
        RamTagger(
            checkpoint=ram_reference / "tiny_ram.pth",
            model_config=ram_reference / "tiny_ram_config.json",
            tag_list=tmp_path / "short.txt",
        )
    # Fewer thresholds than tags: the rest take upstream's default 0.68.
    (tmp_path / "thr60.txt").write_text("\n".join(thresholds[:60]), encoding="utf-8")
    partial = RamTagger(
        checkpoint=ram_reference / "tiny_ram.pth",
        model_config=ram_reference / "tiny_ram_config.json",
        thresholds=tmp_path / "thr60.txt",
    )
    np.testing.assert_array_equal(partial.thresholds.numpy()[60:], np.float32(0.68))
    np.testing.assert_array_equal(partial.thresholds.numpy()[:60], ref["thresholds"][:60])
    (tmp_path / "bad_thr.txt").write_text("0.65\nabc\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"bad_thr.txt:2: 'abc' is not a number"):
        RamTagger(
            checkpoint=ram_reference / "tiny_ram.pth",
            model_config=ram_reference / "tiny_ram_config.json",
            thresholds=tmp_path / "bad_thr.txt",
        )


def test_wrong_files_give_clear_errors(ram_reference, shared_data, tmp_path):
    vocabulary = shared_data / "ram-vocabulary"
    with pytest.raises(InputError, match="use --tagger ram_plus"):
        RamTagger(
            checkpoint=ram_reference / "tiny_ram_plus.pth", model_config=ram_reference / "tiny_ram_plus_config.json"
        )
    # A checkpoint alone takes the official tag list and thresholds shipped in data/ram/ ...
    with pytest.raises(InputError, match="label_embed has 64 rows but 4585 tags"):
        RamTagger(checkpoint=ram_reference / "tiny_ram.pth")
    # ... one of the two files alone is not enough
    with pytest.raises(InputError, match="needs --tag-list"):
        RamTagger(checkpoint=ram_reference / "tiny_ram.pth", tag_list=vocabulary / "ram_tag_list.txt")
    # a RAM++ file given to the RAM tagger and the reverse (upstream issue #129) are named as such
    with pytest.raises(InputError, match=r"tiny_ram_plus.pth: this is a RAM\+\+ checkpoint: use --tagger ram_plus"):
        RamTagger(checkpoint=ram_reference / "tiny_ram_plus.pth")
    with pytest.raises(InputError, match=r"this is a RAM\+\+ checkpoint: use --tagger ram_plus"):
        RamTagger(checkpoint=ram_reference / "tiny_ram_plus.pth", model_config=ram_reference / "tiny_ram_config.json")
    with pytest.raises(InputError, match="tiny_ram.pth: this is a RAM checkpoint: use --tagger ram"):
        RamPlusTagger(checkpoint=ram_reference / "tiny_ram.pth")
    # Full size with the real 4585-tag list, but a tiny checkpoint: the label_embed rows disagree.
    with pytest.raises(InputError, match="label_embed has 64 rows but 4585 tags"):
        RamTagger(
            checkpoint=ram_reference / "tiny_ram.pth",
            tag_list=vocabulary / "ram_tag_list.txt",
            thresholds=vocabulary / "ram_tag_list_threshold.txt",
        )
    with pytest.raises(InputError, match="checkpoint not found"):
        RamTagger(checkpoint=tmp_path / "nope.pth", model_config=ram_reference / "tiny_ram_config.json")
    (tmp_path / "garbage.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="garbage.pth: not a torch checkpoint"):
        RamTagger(checkpoint=tmp_path / "garbage.pth", model_config=ram_reference / "tiny_ram_config.json")


# ---------------------------------------------------------------- weights-only safety + conversion


def test_pickled_checkpoint_is_refused_and_converted_with_trust(ram_reference, tmp_path, tiny):
    stored = torch.load(ram_reference / "tiny_ram.pth", weights_only=True)["model"]
    pickled = tmp_path / "ram_pickled.pth"
    # Upstream's training scripts save a config object beside the weights: not weights-only.
    torch.save({"model": stored, "config": argparse.Namespace(lr=1e-4), "epoch": 3}, pickled)
    config = ram_reference / "tiny_ram_config.json"
    with pytest.raises(UnsafeCheckpointError) as refused:
        RamTagger(checkpoint=pickled, model_config=config)
    message = str(refused.value)
    assert "weights_only=True" in message and "\n" not in message
    assert f"tagmap convert-ram-checkpoint --trust-checkpoint {pickled} " in message

    converted = tmp_path / "ram_weights_only.pth"
    assert tagmap_main(["convert-ram-checkpoint", str(pickled), str(converted)]) == 2  # no trust flag
    assert not converted.exists()
    with pytest.raises(TagmapError, match="--trust-checkpoint"):
        from tagmap.cli.convert_ram_checkpoint import convert

        convert(pickled, converted, trust_checkpoint=False)
    assert tagmap_main(["convert-ram-checkpoint", "--trust-checkpoint", str(pickled), str(converted)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ram_pickled.pth", "ram_weights_only.pth"]  # no temporaries
    reloaded = torch.load(converted, weights_only=True)
    assert set(reloaded) == {"model"} and set(reloaded["model"]) == set(stored)

    tagger = RamTagger(checkpoint=converted, model_config=config)
    ref = tiny["ram"][1]
    logits = tagger.forward_logits(torch.from_numpy(ref["pixel_values"])).numpy()
    assert np.abs(logits - ref["logits"]).max() <= LOGIT_TOLERANCE

    slim = tmp_path / "ram_slim.pth"
    assert (
        tagmap_main(["convert-ram-checkpoint", "--trust-checkpoint", "--drop-captioning", str(pickled), str(slim)]) == 0
    )
    assert not any(k.startswith("tag_encoder.") for k in torch.load(slim, weights_only=True)["model"])
    assert RamTagger(checkpoint=slim, model_config=config).load_report.ignored_captioning == []


# ---------------------------------------------------------------- GPU (only where one is present)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here; autocast is documented in docs/ram.md")
@pytest.mark.parametrize("name", list(MODELS))
def test_cuda_float32_and_autocast(ram_reference, name):
    cls, stem = MODELS[name]
    ref = np.load(ram_reference / f"{stem}_io.npz")
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    exact = cls(
        checkpoint=ram_reference / f"{stem}.pth",
        model_config=ram_reference / f"{stem}_config.json",
        device="cuda",
        autocast=False,
    )
    logits = exact.forward_logits(torch.from_numpy(ref["pixel_values"])).numpy()
    assert np.abs(logits - ref["logits"]).max() <= 1e-4
    mixed = cls(
        checkpoint=ram_reference / f"{stem}.pth", model_config=ram_reference / f"{stem}_config.json", device="cuda"
    )
    logits = mixed.forward_logits(torch.from_numpy(ref["pixel_values"])).numpy()
    assert np.abs(logits - ref["logits"]).max() <= 0.1


@pytest.mark.slow
def test_full_size_checkpoint_round_trip(shared_data, tmp_path):
    """Full-size RAM++ (Swin-L 384, 4585 tags) with random weights: saved as upstream lays out a
    checkpoint, loaded through the tagger with the real tag files, same logits as the source model."""
    torch.manual_seed(0)
    source = RamModel(RamArchitecture.full_size(num_tags=4585, plus=True)).eval()
    source.compute_buffers()
    pixel_values = torch.randn(1, 3, 384, 384)
    intermediates: dict[str, torch.Tensor] = {}
    with torch.inference_mode():
        expected = source.forward_logits(pixel_values, intermediates)
    assert intermediates["swin_out_with_avg_token"].shape == (1, 145, 1536)
    torch.save({"model": source.state_dict()}, tmp_path / "ram_plus_full.pth")
    del source
    vocabulary = shared_data / "ram-vocabulary"
    tagger = RamPlusTagger(
        checkpoint=tmp_path / "ram_plus_full.pth",
        tag_list=vocabulary / "ram_tag_list.txt",
        thresholds=vocabulary / "ram_tag_list_threshold.txt",
    )
    assert len(tagger.load_report.consumed) == 367 and len(tagger.load_report.checked_buffers) == 35
    logits = tagger.forward_logits(pixel_values)
    assert logits.shape == (1, 4585) and torch.equal(logits, expected)


# ---------------------------------------------------------------- end to end through `tagmap tag`


@pytest.mark.parametrize("name", list(MODELS))
def test_tagmap_tag_command_reproduces_reference_tags_from_photo_files(
    ram_reference, shared_data, tmp_path, capsys, name
):
    import json

    from PIL import Image

    _, stem = MODELS[name]
    ref = np.load(ram_reference / f"{stem}_io.npz")
    pets_crop = tmp_path / "pets_crop.png"  # lossless, so the crop reaches the tagger unchanged
    Image.fromarray(
        np.asarray(Image.open(shared_data / "coral-tflite" / "images" / "pets.jpg").convert("RGB"))[100:260, 150:350]
    ).save(pets_crop)
    photos = [
        shared_data / "7scenes_redkitchen_tsdf_subset" / "frames" / "frame-000000.color.jpg",
        shared_data / "coral-tflite" / "images" / "grace_hopper.bmp",
        shared_data / "coral-tflite" / "images" / "hot_dog.jpg",
        pets_crop,
    ]
    argv = [
        "tag",
        "--tagger",
        name,
        "--checkpoint",
        str(ram_reference / f"{stem}.pth"),
        "--model-config",
        str(ram_reference / f"{stem}_config.json"),
        "--no-crop-ensemble",  # the reference tags are one pass over the full image
        *map(str, photos),
        "--json",
    ]
    assert tagmap_main(argv) == 0
    records = json.loads(capsys.readouterr().out)
    assert [r["image"] for r in records] == [str(p) for p in photos]
    assert [" | ".join(t["tag"] for t in r["tags"]) for r in records] == list(ref["tags"])
    tag_index = {t: i for i, t in enumerate(ref["tag_list"])}
    for row, record in enumerate(records):
        for item in record["tags"]:
            assert abs(item["confidence"] - ref["probs"][row, tag_index[item["tag"]]]) <= 2e-6
