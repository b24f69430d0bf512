"""The offline default tagger's indoor prior: ImageNet classes implausible in a room (animals,
vehicles, landforms, outdoor structures; data/imagenet_indoor.tsv) count only when confident."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tagmap.errors import InputError
from tagmap.imaging import load_rgb
from tagmap.taggers.base import TaggerInput
from tagmap.taggers.efficientnet import EfficientNetLite0Tagger, load_imagenet_classes, load_indoor_table


@pytest.fixture(scope="module")
def taggers():
    return EfficientNetLite0Tagger(), EfficientNetLite0Tagger(implausible_floor=None)


def index_of(name: str) -> int:
    return next(i for i, c in enumerate(load_imagenet_classes()) if c.split(",")[0].strip() == name)


def test_indoor_table_by_class_meaning():
    table = load_indoor_table()
    assert len(table) == 1000
    for name in (
        "forklift",
        "jeep",
        "snowplow",
        "lawn mower",
        "gas pump",
        "volcano",
        "golden retriever",
        "tabby",
        "suspension bridge",
        "daisy",
    ):
        assert table[index_of(name)][0] is False, name
    for name in (
        "refrigerator",
        "studio couch",
        "dining table",
        "desk",
        "television",
        "library",
        "bannister",
        "bathtub",
        "bucket",
        "pizza",
        "mousetrap",
    ):
        assert table[index_of(name)][0] is True, name


def test_an_implausible_class_counts_only_when_confident(taggers, monkeypatch):
    """Constructed softmax outputs, answers known by hand."""
    tagger = taggers[0]
    jeep, table_class = index_of("jeep"), index_of("dining table")
    assert tagger.class_tags[jeep] == ["jeep"] and "table" in tagger.class_tags[table_class]

    def fake_forward(views):  # one view per image (grid 0 is not needed: every view gets the same row)
        probs = torch.zeros(len(views), 1000)
        probs[:, jeep], probs[:, table_class] = fake_forward.jeep, 0.3
        return probs

    monkeypatch.setattr(tagger, "_forward_array", fake_forward)  # the forward seam (normalised views)
    image = TaggerInput(np.zeros((64, 64, 3), np.uint8))
    fake_forward.jeep = 0.45
    assert dict(tagger.tag_batch([image])[0]).keys() == {"table"}
    fake_forward.jeep = 0.6
    tags = dict(tagger.tag_batch([image])[0])
    assert tags.keys() == {"jeep", "table"} and tags["jeep"] == pytest.approx(0.6)
    monkeypatch.setattr(taggers[1], "_forward_array", fake_forward)
    fake_forward.jeep = 0.45
    assert dict(taggers[1].tag_batch([image])[0]).keys() == {"jeep", "table"}


def test_real_kitchen_photos_lose_the_vehicles_and_keep_the_rest(taggers, shared_data):
    """Mip-NeRF 360 "kitchen" (issue 14): forklift, snowplow, mower, dog from the old default."""
    now, before = taggers
    folder = shared_data / "mipnerf360_kitchen_vggsfm" / "images"
    inputs = [TaggerInput(load_rgb(folder / f"{i:02d}.png")) for i in (0, 1, 4, 8, 9)]
    old, new = before.tag_batch(inputs), now.tag_batch(inputs)
    gone = {"forklift", "snowplow", "mower", "dog", "school bus", "harvester", "plow"}
    assert gone & {t for tags in old for t, _ in tags} >= {"forklift", "snowplow", "mower", "dog"}
    assert not gone & {t for tags in new for t, _ in tags}
    # the other tags keep their confidences exactly (no implausible class feeds them here)
    for o, n in zip(old, new):
        assert dict(n) == {t: c for t, c in o if t not in gone}


def test_option_is_checked_and_described(taggers):
    with pytest.raises(InputError, match="implausible_floor"):
        EfficientNetLite0Tagger(implausible_floor=0.0)
    d = taggers[0].describe()
    assert d["implausible_floor"] == 0.5 and len(d["indoor_table_sha256"]) == 64
    assert d["id"] == "efficientnet-lite0@2"
