"""Crop ensemble and depth filter, on constructed cases whose answers are known by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tagmap.errors import InputError
from tagmap.filters import CropEnsemble, centre_crop_box, crop_input, depth_filter, depth_filter_arrays
from tagmap.taggers.base import Tagger, TaggerInput
from tagmap.taggers.labels import LabelsTagger

H, W = 200, 400  # 5 % borders: 10 px rows, 20 px columns; 10 %: 20 px rows, 40 px columns


def _labels_tagger(tmp_path) -> LabelsTagger:
    table = tmp_path / "table.json"
    table.write_text(json.dumps({"1": "edge", "2": "ring", "3": "middle", "4": "middle"}))
    return LabelsTagger(label_table=table, min_pixel_fraction=0.0)


def _frame() -> TaggerInput:
    """Instance 1 only inside the outer 5 % border, 2 only between 5 % and 10 %, 3/4 in the centre."""
    labels = np.zeros((H, W), np.uint16)
    labels[0:5, 100:200] = 1  # top rows 0..4: removed by both crops
    labels[195:200, 0:10] = 1
    labels[100:110, 25:35] = (
        2  # columns 25..34: inside the 5 % crop (starts at 20), outside the 10 % crop (starts at 40)
    )
    labels[80:120, 150:250] = 3
    labels[90:100, 260:300] = 4
    image = np.zeros((H, W, 3), np.uint8)
    return TaggerInput(image=image, labels=labels, path="frame.png")


def test_centre_crop_boxes_by_hand():
    assert centre_crop_box(640, 480, 0.05) == (32, 24, 608, 456)
    assert centre_crop_box(640, 480, 0.10) == (64, 48, 576, 432)
    item = crop_input(_frame(), 0.10)
    assert item.image.shape == (160, 320, 3) and item.labels.shape == (160, 320)
    # the crop of the labels is the same window as the crop of the image
    np.testing.assert_array_equal(item.labels, _frame().labels[20:180, 40:360])


def test_crop_ensemble_keeps_only_tags_every_crop_agrees_on(tmp_path):
    tagger = _labels_tagger(tmp_path)
    full = dict(tagger.tag_batch([_frame()])[0])
    assert set(full) == {"edge", "ring", "middle"}
    ensemble = CropEnsemble(tagger)
    out = ensemble.tag_batch([_frame()])[0]
    # edge vanishes in both crops, ring in the 10 % crop: only middle survives ...
    assert [t for t, _ in out] == ["middle"]
    # ... with the full image's confidence: (40*100 + 10*40) / (200*400), summed over instances 3 and 4
    assert out[0][1] == pytest.approx((40 * 100 + 10 * 40) / (H * W))
    assert out[0][1] == pytest.approx(full["middle"])
    # a single 5 % crop keeps the ring
    assert {t for t, _ in CropEnsemble(tagger, crop_fractions=(0.05,)).tag_batch([_frame()])[0]} == {"ring", "middle"}


class _CountingTagger(Tagger):
    """Records each tag_batch call and the batch_size in force during it; tags 'x' on every input."""

    name = "counting"
    version = "1"

    def __init__(self) -> None:
        super().__init__()
        self.batch_size = 4
        self.calls: list[tuple[int, int]] = []

    @property
    def vocabulary(self) -> list[str]:
        return ["x"]

    def tag_batch(self, inputs):
        self.calls.append((len(inputs), self.batch_size))
        return [[("x", float(i.image.shape[1]))] for i in inputs]


def test_crop_ensemble_sends_all_crops_in_one_call_with_scaled_batch():
    inner = _CountingTagger()
    ensemble = CropEnsemble(inner)
    frames = [TaggerInput(image=np.zeros((100, 200, 3), np.uint8), path=f"{k}.png") for k in range(5)]
    out = ensemble.tag_batch(frames)
    assert inner.calls == [(15, 12)]  # 5 frames x (full + 2 crops) in ONE call, batch_size 4 -> 12 for it
    assert inner.batch_size == 4  # restored afterwards
    assert out == [[("x", 200.0)]] * 5  # the full image's confidence (its width here), not a crop's
    assert ensemble.tagger_id == "counting@1+crops(0.05,0.1)"
    assert ensemble.vocabulary == ["x"]


def test_crop_ensemble_rejects_bad_fractions_and_mismatched_labels(tmp_path):
    with pytest.raises(InputError):
        CropEnsemble(_CountingTagger(), crop_fractions=(0.6,))
    bad = TaggerInput(image=np.zeros((10, 10, 3), np.uint8), labels=np.zeros((5, 5), np.uint16), path="bad.png")
    with pytest.raises(InputError, match="bad.png"):
        CropEnsemble(_labels_tagger(tmp_path)).tag_batch([bad])


def test_depth_filter_reasons():
    assert depth_filter(1.5, 1.2) is None
    assert depth_filter(0.6, 0.6) is None  # "under 0.6 m" drops; exactly 0.6 m stays
    assert depth_filter(0.42, 0.9) == "mean depth 0.42 m < 0.6 m"
    assert depth_filter(0.9, 0.5) == "median depth 0.50 m < 0.6 m"
    assert depth_filter(0.3, 0.25) == "mean depth 0.30 m < 0.6 m; median depth 0.25 m < 0.6 m"
    assert depth_filter(float("nan"), float("nan")) == "no valid depth"
    assert depth_filter(0.9, 0.8, min_depth_m=1.0) == "mean depth 0.90 m < 1 m; median depth 0.80 m < 1 m"


def test_depth_filter_arrays_matches_scalar():
    means = np.array([1.5, 0.42, 0.9, 0.3, math.nan, 0.6])
    medians = np.array([1.2, 0.9, 0.5, 0.25, math.nan, 0.6])
    keep, reasons = depth_filter_arrays(means, medians)
    np.testing.assert_array_equal(keep, [True, False, False, False, False, True])
    assert reasons == [depth_filter(a, b) for a, b in zip(means, medians)]


def test_depth_filter_on_real_depth(sevenscenes):
    """A real 7-Scenes frame is kept; the same frame seen 'through' a close wall (depth scaled) is dropped."""
    from tagmap.depth import load_depth_m

    depth = load_depth_m(sevenscenes / "frames" / "frame-000000.depth.png")
    valid = depth[depth > 0]
    mean, median = float(valid.mean()), float(np.median(valid))
    assert depth_filter(mean, median) is None
    close = valid * (0.5 / median)
    reason = depth_filter(float(close.mean()), float(np.median(close)))
    assert reason is not None and "median depth 0.50 m < 0.6 m" in reason
