"""The tagging stage's speed path keeps the tags (issue 12): two-phase taggers, the normalisation
table, and ``tag_in_chunks`` with a reader thread, on real 7-Scenes frames (16 of them)."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch

from tagmap.errors import InputError
from tagmap.filters import CropEnsemble
from tagmap.imaging import load_rgb
from tagmap.stages.tagging import TagItem, chunk_name, tag_in_chunks
from tagmap.taggers.base import Tagger, TaggerInput
from tagmap.taggers.efficientnet import EfficientNetLite0Tagger

N_FRAMES = 16


@pytest.fixture(scope="module")
def engine():
    return CropEnsemble(EfficientNetLite0Tagger(batch_size=4), (0.05, 0.10))


@pytest.fixture(scope="module")
def frames(sevenscenes):
    return sorted((sevenscenes / "frames").glob("frame-*.color.jpg"))[::12][:N_FRAMES]


def load(item: TagItem) -> TaggerInput:
    return TaggerInput(image=load_rgb(item.image_path), path=item.image_path)


def test_normalisation_gives_the_bits_of_the_per_pixel_formula(engine, frames):
    tagger = engine.tagger
    views = np.concatenate([tagger._views(load_rgb(p), str(p)) for p in frames[:2]])
    old = torch.from_numpy(views).permute(0, 3, 1, 2).float()  # what main fed the model
    old = (old / 255.0 - 0.5) / 0.5
    new = torch.from_numpy(tagger._input_array(views)).permute(0, 3, 1, 2)
    assert torch.equal(old, new) and old.stride() == new.stride() and old.dtype == new.dtype
    levels = np.arange(256, dtype=np.uint8).reshape(1, 16, 16, 1).repeat(3, axis=3)  # every level
    by_torch = (torch.from_numpy(levels).float() / 255.0 - 0.5) / 0.5
    assert torch.equal(by_torch, torch.from_numpy(tagger._input_array(levels)))


def test_two_phases_equal_tag_batch(engine, frames, tmp_path):
    inputs = [TaggerInput(load_rgb(p), path=str(p)) for p in frames[:6]]
    direct = engine.tag_batch(inputs)
    assert engine.run_prepared(engine.prepare_batch(inputs)) == direct
    assert sum(len(t) for t in direct) > 6
    # a tagger with only tag_batch (the base protocol) inside the ensemble: the same too
    from tests.test_filters import _CountingTagger

    inner = _CountingTagger()
    ens = CropEnsemble(inner)
    frames_ = [TaggerInput(image=np.zeros((100, 200, 3), np.uint8), path=f"{k}.png") for k in range(5)]
    assert ens.run_prepared(ens.prepare_batch(frames_)) == ens.tag_batch(frames_)
    assert inner.calls == [(15, 12), (15, 12)]  # same single call, same scaled batch size


def test_reader_thread_gives_the_same_rows_and_resumes(engine, frames, tmp_path):
    items = [TagItem(p.name, str(p)) for p in frames]
    plain = tag_in_chunks(items, engine.tag_batch, load, tmp_path / "a", 4)
    two = tag_in_chunks(
        items, engine.tag_batch, load, tmp_path / "b", 4, prepare=engine.prepare_batch, run_prepared=engine.run_prepared
    )
    assert two == plain and len(plain) > N_FRAMES
    # resume: drop two chunks; only those are tagged again, through the reader thread
    (tmp_path / "b" / chunk_name(1)).unlink()
    (tmp_path / "b" / chunk_name(3)).unlink()
    loaded = []

    def counting_load(item):
        loaded.append(item.viewpoint_id)
        return load(item)

    stats: dict = {}
    again = tag_in_chunks(
        items,
        engine.tag_batch,
        counting_load,
        tmp_path / "b",
        4,
        stats=stats,
        prepare=engine.prepare_batch,
        run_prepared=engine.run_prepared,
    )
    assert again == plain
    assert stats == {"batches": 4, "reused": 2, "tagged": 2}
    assert loaded == [it.viewpoint_id for it in items[4:8] + items[12:16]]


def test_a_bad_frame_fails_at_its_batch_after_the_earlier_ones_are_written(engine, frames, tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    items = [TagItem(p.name, str(p)) for p in frames[:8]] + [TagItem("broken", str(bad))]
    seen_threads = set()

    def recording_load(item):
        seen_threads.add(threading.current_thread().name)
        return load(item)

    with pytest.raises(InputError, match="broken.jpg"):
        tag_in_chunks(
            items,
            engine.tag_batch,
            recording_load,
            tmp_path / "c",
            4,
            prepare=engine.prepare_batch,
            run_prepared=engine.run_prepared,
        )
    # batches 0 and 1 were tagged and written before batch 2's load error surfaced
    assert [p.name for p in sorted((tmp_path / "c").glob("chunk-*.json"))] == [chunk_name(0), chunk_name(1)]
    assert json.loads((tmp_path / "c" / chunk_name(0)).read_text())["viewpoint_ids"] == [
        it.viewpoint_id for it in items[:4]
    ]
    assert all(n.startswith("tagmap-reader") for n in seen_threads)


class _Recorder(Tagger):
    name = "recorder"
    version = "1"

    def __init__(self):
        super().__init__()
        self.order = []

    @property
    def vocabulary(self):
        return ["x"]

    def tag_batch(self, inputs):
        self.order.append([i.path for i in inputs])
        return [[("x", 1.0)] for _ in inputs]


def test_batches_keep_their_boundaries_and_order(tmp_path):
    items = [TagItem(f"v{k}", f"{k}.png") for k in range(10)]
    rec = _Recorder()
    rows = tag_in_chunks(
        items,
        rec.tag_batch,
        lambda it: TaggerInput(np.zeros((8, 8, 3), np.uint8), path=it.image_path),
        tmp_path,
        4,
        prepare=rec.prepare_batch,
        run_prepared=rec.run_prepared,
    )
    assert rec.order == [["0.png", "1.png", "2.png", "3.png"], ["4.png", "5.png", "6.png", "7.png"], ["8.png", "9.png"]]
    assert [r[1] for r in rows] == [f"v{k}" for k in range(10)]


def test_the_reader_thread_runs_only_where_a_core_would_idle(monkeypatch):
    from tagmap.stages.tagging import reader_thread_pays_off

    cores = len(__import__("os").sched_getaffinity(0))
    gpu, cpu = Tagger(device="cuda:0"), Tagger(device="cpu")
    assert reader_thread_pays_off(gpu)  # the CPU idles while the GPU runs the forward
    monkeypatch.setattr(torch, "get_num_threads", lambda: cores)
    assert not reader_thread_pays_off(cpu)  # torch on every core: a reader thread only competes
    monkeypatch.setattr(torch, "get_num_threads", lambda: cores - 1)
    assert reader_thread_pays_off(cpu) == (cores > 1)
    assert not reader_thread_pays_off(cpu, busy=True)  # no idle core on a busy machine: the niced reader starves
    assert reader_thread_pays_off(gpu, busy=True)


def test_a_busy_machine_gets_one_torch_thread(monkeypatch):
    from tagmap.stages import tagging
    from tagmap.stages.options import TaggingOptions

    monkeypatch.setattr(tagging.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(tagging.os, "getloadavg", lambda: (2.6, 1.0, 1.0))
    assert tagging.cpu_threads(TaggingOptions()) == (1, "one thread: the machine is busy (load 2.6 on 2 cores)", True)
    assert tagging.cpu_threads(TaggingOptions(tagger_threads=2)) == (2, "--tagger-threads", False)
    assert tagging.cpu_threads(TaggingOptions(tagger_device="cuda")) == (None, "a GPU tagger", False)
    monkeypatch.setattr(tagging.os, "getloadavg", lambda: (1.4, 1.0, 1.0))  # this build alone
    assert tagging.cpu_threads(TaggingOptions())[0] is None
