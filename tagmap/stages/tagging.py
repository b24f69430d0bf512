"""Stage 5, tagging: tag every kept viewpoint with the (crop-ensembled) tagger, in fixed batches
that survive a kill.

Batch k always holds the same viewpoints; each batch's rows go to one chunk file
(``<stage folder>.partial/chunk-0000k.json``, written atomically), so a killed run resumes with
the batches it has not tagged yet and gives the same rows. The merged rows are written to the
stage folder (``tag_rows.json``); the ``.partial`` folder is removed when the stage completes.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError, TagmapError
from tagmap.mapdir.atomic import remove_temporaries, write_json_atomic, write_text_atomic
from tagmap.names import tag_name
from tagmap.stages import Progress, StageContext, StageOutputs, stage_file
from tagmap.stages.options import TaggingOptions

UPSTREAM = ("ingest", "depth")
ROWS_FILE = "tag_rows.json"
RECORD_FILE = "tagging.json"
RUNS_IN_CHILD = True  # torch (tagmap.stages.process)
PREWARM = ("torch", "tagmap.taggers.efficientnet")  # imported by a prewarmed child before its job comes
TORCH_TAGGERS = ("efficientnet-lite0", "ram", "ram_plus")  # worth prewarming a child for
# images per forward pass on a CPU (with the crop ensemble: one frame and its crops, 15 views of
# the default tagger): as fast per image as 8 frames (120 views) on one or two threads, and the
# pass's activations stay small (peak RSS of the stage 0.8 GB instead of 2.2 GB). A GPU keeps
# passes of --batch-size frames. The chunk files still hold --batch-size frames each.
CPU_PASS_IMAGES = 1
BUSY_LOAD_MARGIN = 0.5  # cpu_threads: a load average of cores + this means the cores are shared

TagRow = tuple[str, str, float | None]  # (tag, viewpoint_id, confidence)


@dataclass(frozen=True)
class Outputs(StageOutputs):
    rows_json: Path = stage_file(ROWS_FILE)
    record_json: Path = stage_file(RECORD_FILE)

    def rows(self) -> list[TagRow]:
        return [(str(t), str(v), c) for t, v, c in json.loads(self.rows_json.read_text())["rows"]]


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


# --- which tagger -------------------------------------------------------------------------------
def default_tagger_name(frames) -> str:
    """``labels`` for label-carrying scene folders, else the offline ImageNet tagger."""
    from tagmap.taggers import DEFAULT_TAGGER

    return "labels" if frames.has_labels and frames.instances_path else DEFAULT_TAGGER


# --- tagging in fixed batches, resumable ---------------------------------------------------------
@dataclass(frozen=True)
class TagItem:
    """One viewpoint to tag: its id, its RGB image and (labels tagger) its instance-id image."""

    viewpoint_id: str
    image_path: str
    labels_path: str | None = None


def chunk_name(index: int) -> str:
    return f"chunk-{index:05d}.json"


class _TagNames:
    """The tagger's names checked at the edge (``tagmap.names.tag_name``: whitespace normalised,
    anything else refused in one line naming the tagger's output), each distinct name once."""

    def __init__(self) -> None:
        self._seen: dict[str, str] = {}

    def __call__(self, tag: object, viewpoint_id: str) -> str:
        key = tag if isinstance(tag, str) else repr(tag)
        if key not in self._seen:
            where = f"the tagger's output for viewpoint {viewpoint_id!r}"
            self._seen[key] = tag_name(
                tag, where, "fix the tagger: docs/artifacts.md, 'Tag names', says what a tag may be"
            )
        return self._seen[key]


def tag_in_chunks(
    items: Sequence[TagItem],
    tag_batch: Callable[[Sequence[Any]], list[list[tuple[str, float]]]],
    load_input: Callable[[TagItem], Any],
    chunk_dir: str | os.PathLike,
    batch_size: int,
    progress: Progress | None = None,
    stats: dict[str, int] | None = None,
    prepare: Callable[[Sequence[Any]], Any] | None = None,
    run_prepared: Callable[[Any], list[list[tuple[str, float]]]] | None = None,
) -> list[TagRow]:
    """Tag ``items`` in fixed batches of ``batch_size``; one chunk file per batch.

    Batch k always holds items[k*B:(k+1)*B], so an interrupted run resumes exactly: a chunk file
    whose frame list matches is reused, every other batch is tagged and its chunk written
    atomically. Returns all (tag, viewpoint_id, confidence) rows in item order; ``stats`` (when
    given) receives the number of batches reused from chunk files and tagged now.

    With ``prepare`` and ``run_prepared`` (a tagger's two phases, ``run_prepared(prepare(x)) ==
    tag_batch(x)``), one reader thread loads and prepares the next batch to tag (decoding, crops,
    resizing, normalising: C code that releases the GIL) while this thread runs the model on the
    current one; the reader runs at a lower priority so that it takes idle core time from the
    model's threads rather than preempting them. The batches and their order do not change.
    """
    if batch_size < 1:
        raise InputError(f"batch size {batch_size}: must be at least 1; pass --batch-size 1 or more")
    chunk_dir = Path(chunk_dir)
    chunk_dir.mkdir(parents=True, exist_ok=True)
    remove_temporaries(chunk_dir, live=True)
    name = _TagNames()
    n_batches = math.ceil(len(items) / batch_size)
    rows: list[TagRow] = []
    counts = {"batches": n_batches, "reused": 0, "tagged": 0}
    from tqdm import tqdm

    batches = [list(items[k * batch_size : (k + 1) * batch_size]) for k in range(n_batches)]
    docs = [_read_chunk(chunk_dir / chunk_name(k), [it.viewpoint_id for it in b]) for k, b in enumerate(batches)]
    todo = [k for k in range(n_batches) if docs[k] is None]
    pool = None
    pending: dict[int, Any] = {}
    if prepare is not None and run_prepared is not None and todo:
        from concurrent.futures import ThreadPoolExecutor

        prepare_fn = prepare

        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tagmap-reader", initializer=_lower_priority)

        def load_and_prepare(k: int) -> Any:
            return prepare_fn([load_input(it) for it in batches[k]])

        pending[todo[0]] = pool.submit(load_and_prepare, todo[0])
    bar = tqdm(
        total=len(items),
        desc="tagging",
        unit="img",
        file=sys.stderr,
        leave=False,
        disable=None if sys.stderr.isatty() else False,
        mininterval=1.0,
    )
    try:
        next_todo = iter(todo[1:])
        for k in range(n_batches):
            batch = batches[k]
            ids = [it.viewpoint_id for it in batch]
            path = chunk_dir / chunk_name(k)
            doc = docs[k]
            if doc is None:
                if pool is not None and run_prepared is not None:
                    prepared = pending.pop(k).result()  # a failure to load raises here, at its batch
                    nxt = next(next_todo, None)
                    if nxt is not None:
                        pending[nxt] = pool.submit(load_and_prepare, nxt)
                    outputs = run_prepared(prepared)
                    del prepared
                else:
                    outputs = tag_batch([load_input(it) for it in batch])
                if len(outputs) != len(batch):
                    raise TagmapError(f"tagger returned {len(outputs)} results for a batch of {len(batch)} images")
                doc = {
                    "viewpoint_ids": ids,
                    "tags": [
                        [[name(t, vid), None if c is None or not np.isfinite(c) else float(c)] for t, c in out]
                        for vid, out in zip(ids, outputs)
                    ],
                }
                write_text_atomic(path, json.dumps(doc) + "\n")
                counts["tagged"] += 1
            else:
                counts["reused"] += 1
            for vid, tags in zip(doc["viewpoint_ids"], doc["tags"]):
                rows.extend((name(t, vid), vid, c) for t, c in tags)
            bar.update(len(batch))
            if progress is not None:
                progress(min((k + 1) * batch_size, len(items)), len(items), f"tagged batch {k + 1}/{n_batches}")
    finally:
        bar.close()
        if pool is not None:
            for f in pending.values():
                f.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
        if stats is not None:
            stats.update(counts)
    return rows


def reader_thread_pays_off(tagger: Any, busy: bool = False) -> bool:
    """Whether ``tag_in_chunks`` should prepare the next batch in a reader thread: only where a
    core would otherwise idle during the forward pass (a GPU tagger, or torch using fewer threads
    than the usable cores, on a machine that is not ``busy``). Measured on 2 cores with torch on
    both (docs/taggers.md): the reader thread made the stage slower (1.39x the model's forward time
    against 1.20x sequential); on a busy machine (load 6, torch on one thread) the niced reader
    starved and the loop took 2.2x the forward time."""
    device = str(getattr(tagger, "device", "cpu") or "cpu")
    if not device.startswith("cpu"):
        return True
    if busy:
        return False
    torch = sys.modules.get("torch")  # a tagger without torch: loading is all there is
    if torch is None:
        return False
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return int(torch.get_num_threads()) < cores


def _lower_priority() -> None:
    """Nice the calling thread (Linux: a thread is a task with its own nice value); best effort."""
    try:
        import threading

        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(19, os.getpriority(os.PRIO_PROCESS, 0) + 10))
    except (AttributeError, OSError):
        pass


def _read_chunk(path: Path, ids: list[str]) -> dict | None:
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return doc if doc.get("viewpoint_ids") == ids else None


def resolve_image_path(frames, image_path: str) -> str:
    """A viewpoint's image path (relative to the scene folder when possible) made absolute."""
    p = Path(image_path)
    if p.is_absolute() or not frames.scene_dir:
        return str(p)
    return str(Path(frames.scene_dir) / p)


def cpu_threads(options: TaggingOptions) -> tuple[int | None, str, bool]:
    """torch's CPU threads for the tagger (None: torch's default), why, and whether the machine
    is busy: ``--tagger-threads``; else one thread on a busy machine (a 1-minute load average of at
    least the cores + 0.5: measured on 2 cores at load 9, two threads ran the default tagger 2-4x
    slower than one, waiting for each other); else torch's default (one per core)."""
    if options.tagger_threads is not None:
        return int(options.tagger_threads), "--tagger-threads", False
    if not str(options.tagger_device).startswith("cpu"):
        return None, "a GPU tagger", False
    busy, load, cores = machine_busy()
    if busy:
        return 1, f"one thread: the machine is busy (load {load:.1f} on {cores} cores)", True
    return None, f"torch's default ({cores} cores, load {load:.1f})", False


def machine_busy() -> tuple[bool, float, int]:
    """(busy, 1-minute load average, usable cores): busy = more than one core and a load of at
    least the cores + ``BUSY_LOAD_MARGIN`` (other processes want the cores too)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    return cores > 1 and load >= cores + BUSY_LOAD_MARGIN, load, cores


def needs_torch(options: TaggingOptions, frames=None, scene_dir: str | os.PathLike | None = None) -> bool:
    """Whether the stage's tagger is one of the torch taggers: ``auto`` resolved on ``frames``,
    or, before ingest, guessed from the scene folder (a label-carrying one gets the labels tagger)."""
    if options.tagger != "auto":
        return options.tagger in TORCH_TAGGERS
    if frames is not None:
        return default_tagger_name(frames) in TORCH_TAGGERS
    scene = Path(scene_dir or ".")
    return not ((scene / "instances.json").is_file() and (scene / "labels").is_dir())


def forward_pass_kwargs(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """A model tagger's constructor options with its forward-pass size: ``CPU_PASS_IMAGES`` on a
    CPU, ``batch_size`` (the chunk size) on a GPU."""
    out = dict(kwargs)
    if "batch_size" in out and str(out.get("device", "cpu")).startswith("cpu"):
        out["batch_size"] = min(int(out["batch_size"]), CPU_PASS_IMAGES)
    return out


# --- the stage ------------------------------------------------------------------------------------
def run(options: TaggingOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    from tagmap.imaging import load_labels, load_rgb
    from tagmap.taggers import create_tagger
    from tagmap.taggers.base import TaggerInput

    frames = inputs["ingest"].frames()
    viewpoints = inputs["depth"].viewpoints()
    name = options.tagger
    if name == "auto":
        name = default_tagger_name(frames)
    if name == "labels" and not frames.has_labels:
        raise InputError(
            f"{frames.scene_dir}: --tagger labels needs labels/ images (a label-carrying scene folder); "
            "pass another --tagger"
        )
    kwargs = options.tagger_kwargs(name, frames.instances_path)
    started = time.perf_counter()
    threads, threads_why, busy = cpu_threads(options) if name != "labels" else (None, "no model", False)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    tagger = create_tagger(name, **forward_pass_kwargs(kwargs))
    model_s = time.perf_counter() - started
    engine = tagger
    crops = tuple(float(c) for c in options.crop_fractions)
    if options.crop_ensemble and crops:
        from tagmap.filters import CropEnsemble

        engine = CropEnsemble(tagger, crop_fractions=crops)
    items = []
    for i in np.flatnonzero(viewpoints.kept):
        f = frames.by_id(str(viewpoints.viewpoint_id[i]))
        items.append(TagItem(f.frame_id, resolve_image_path(frames, str(viewpoints.image_path[i])), f.labels_path))

    def load(item: TagItem) -> TaggerInput:
        labels = load_labels(item.labels_path) if item.labels_path and name == "labels" else None
        return TaggerInput(image=load_rgb(item.image_path), labels=labels, path=item.image_path)

    stats: dict[str, Any] = {}
    reader = reader_thread_pays_off(tagger, busy=busy)
    started = time.perf_counter()
    rows = tag_in_chunks(
        items,
        engine.tag_batch,
        load,
        context.partial_dir,
        options.batch_size,
        context.progress,
        stats,
        prepare=engine.prepare_batch if reader else None,
        run_prepared=engine.run_prepared if reader else None,
    )
    timing = {"model_s": round(model_s, 3), "tagging_s": round(time.perf_counter() - started, 3)}
    torch_threads = sys.modules["torch"].get_num_threads() if "torch" in sys.modules else None
    context.note(f"tagger threads: {torch_threads} ({threads_why})", threads=torch_threads)
    context.note(
        f"tagged {stats.get('tagged', 0)} batches, reused {stats.get('reused', 0)} from chunk files", **stats, **timing
    )
    write_json_atomic(out_dir / ROWS_FILE, {"rows": [list(r) for r in rows]})
    record = {
        "tagger": tagger.describe(),
        "tagger_id": tagger.tagger_id,
        "tagger_name": name,
        "options": kwargs,
        "crop_ensemble": engine is not tagger,
        "crop_fractions": list(crops),
        "n_tagged": len(items),
        "n_rows": len(rows),
    }
    write_json_atomic(out_dir / RECORD_FILE, record)
    summary = {k: record[k] for k in ("tagger_id", "n_tagged", "n_rows", "crop_ensemble")}
    return Outputs.at(out_dir, summary)
