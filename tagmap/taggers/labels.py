"""Tags from per-pixel label images (procedural scenes, label-carrying datasets).

Each pixel of ``TaggerInput.labels`` holds an instance (or semantic) id, 0 = none. A label table
maps ids to tag names: either a scene folder's ``instances.json`` (``instances=``; id -> class,
and room structure of kind ``region`` -> the room's class, so a camera standing in a kitchen
gets ``kitchen`` from its floor and walls) or a plain table (``label_table=``, JSON or TSV).

A frame's tags are the classes of the instances it shows: an instance covering less than
``min_pixel_fraction`` of the image is not tagged; a tag's confidence is the share of image
pixels of its class's remaining instances, summed. For evaluation an optional, seeded noise
model drops true tags (``false_negative_rate``) and adds absent vocabulary tags
(``false_positive_rate``); its random draws depend only on ``seed`` and the image path, so the
same frame gets the same noise in every run, in any batch, in any process.
"""

from __future__ import annotations

import csv
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.names import tag_name
from tagmap.taggers import LABELS_MIN_PIXEL_FRACTION
from tagmap.taggers.base import Tagger, TaggerInput, TagList

MAX_ID = 65535


def read_label_table(path: str | Path) -> dict[int, str]:
    """``{id: tag}`` from a JSON object (``{"3": "chair"}``), a JSON list of ``{"id", "tag"}``
    records, or a TSV/CSV with columns ``id`` and ``tag`` (a header row is optional)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: label table not found (check the path)")
    text = p.read_text(encoding="utf-8")
    table: dict[int, str] = {}
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}: invalid JSON ({exc.msg} at line {exc.lineno}); fix the label table") from None
        if isinstance(doc, dict) and isinstance(doc.get("labels"), (dict, list)):
            doc = doc["labels"]
        items = (
            doc.items()
            if isinstance(doc, dict)
            else (((r.get("id"), r.get("tag", r.get("class"))) if isinstance(r, dict) else (None, None)) for r in doc)
            if isinstance(doc, list)
            else None
        )
        if items is None:
            raise InputError(f'{p}: label table must be a JSON object {{id: tag}} or a list of {{"id", "tag"}}')
        for key, tag in items:
            _add_row(p, table, key, tag)
    else:
        delimiter = "," if p.suffix.lower() == ".csv" else "\t"
        for row in csv.reader(text.splitlines(), delimiter=delimiter):
            if not row or row[0].startswith("#"):
                continue
            if len(row) < 2:
                raise InputError(f"{p}: row {row!r} needs two columns: id, tag")
            if row[0].strip().lower() == "id":
                continue  # header
            _add_row(p, table, row[0].strip(), row[1].strip())
    if not table:
        raise InputError(f"{p}: label table is empty")
    return table


def _add_row(path: Path, table: dict[int, str], key: object, tag: object) -> None:
    try:
        label_id = int(str(key))
    except ValueError:
        raise InputError(f"{path}: label id {key!r} is not an integer") from None
    if not 1 <= label_id <= MAX_ID:
        raise InputError(f"{path}: label id {label_id} outside 1..{MAX_ID} (0 means 'no label')")
    if not isinstance(tag, str) or not tag.strip():
        raise InputError(f"{path}: label id {label_id} needs a non-empty tag name")
    table[label_id] = tag_name(tag, f"{path}: label id {label_id}", "fix the tag name in the label table")


def instances_label_table(path: str | Path) -> dict[int, str]:
    """``{instance id: tag}`` from a scene folder's ``instances.json``.

    Objects give their class; regions (room floor, walls, ceiling) give the class of the room
    they belong to (a room ``bedroom 2`` of class ``bedroom`` tags ``bedroom``).
    """
    from tagmap.scenes.scene_folder import read_instances_json

    p = Path(path)
    if p.is_dir():
        p = p / "instances.json"
    if not p.is_file():
        raise InputError(f"{p}: instances.json not found (pass a scene folder's instances.json)")
    instances, rooms = read_instances_json(p)
    room_class = {r.name: r.class_name for r in rooms}
    table: dict[int, str] = {}
    for inst in instances:
        if inst.kind == "region":
            table[inst.id] = room_class.get(inst.class_name, room_class.get(inst.room or "", inst.class_name))
        else:
            table[inst.id] = inst.class_name
    return table


def _stable_seed(seed: int, key: str) -> int:
    """A 64-bit seed from ``seed`` and a string, identical across processes (unlike ``hash``)."""
    digest = hashlib.sha256(f"{int(seed)}\0{key}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


class LabelsTagger(Tagger):
    """Tags from label images through an id -> tag table, with an optional seeded noise model.

    Options (keyword only):
      instances           a scene folder's instances.json (or the folder itself).
      label_table         JSON / TSV / CSV id -> tag table (instead of ``instances``).
      min_pixel_fraction  instances covering a smaller share of the image are not tagged.
      false_positive_rate probability, per image and per vocabulary tag the image does not
                          show, of reporting it anyway (confidence drawn uniformly in
                          [min_pixel_fraction, 0.05]).
      false_negative_rate probability, per image and per true tag, of dropping it.
      seed                seed of the noise model (combined with the image path).
      unknown_ids         "error" (default): an id missing from the table is an InputError
                          naming the image; "ignore": such pixels count as unlabelled.
    """

    name = "labels"
    version = "2"  # 2: under the crop ensemble each crop draws its own noise (path#crop0.05)
    OPTION_KEYWORDS = {
        "labels_min_pixel_fraction": "min_pixel_fraction",
        "labels_false_positive_rate": "false_positive_rate",
        "labels_false_negative_rate": "false_negative_rate",
        "labels_seed": "seed",
    }

    def __init__(
        self,
        *,
        instances: str | Path | None = None,
        label_table: str | Path | None = None,
        min_pixel_fraction: float = LABELS_MIN_PIXEL_FRACTION,
        false_positive_rate: float = 0.0,
        false_negative_rate: float = 0.0,
        seed: int = 0,
        unknown_ids: str = "error",
        device: str = "cpu",
    ) -> None:
        super().__init__(device=device)
        if (instances is None) == (label_table is None):
            raise InputError(
                "labels tagger: pass exactly one of instances= (a scene's instances.json) or label_table= (JSON/TSV "
                "id -> tag)"
            )
        for name, rate in (("false_positive_rate", false_positive_rate), ("false_negative_rate", false_negative_rate)):
            if not 0.0 <= float(rate) <= 1.0:
                raise InputError(f"labels tagger: {name} must be in [0, 1], got {rate}")
        if not 0.0 <= float(min_pixel_fraction) < 1.0:
            raise InputError(f"labels tagger: min_pixel_fraction must be in [0, 1), got {min_pixel_fraction}")
        if unknown_ids not in ("error", "ignore"):
            raise InputError(f"labels tagger: unknown_ids must be 'error' or 'ignore', got {unknown_ids!r}")
        self.source = str(instances if instances is not None else label_table)
        self.table = instances_label_table(instances) if instances is not None else read_label_table(str(label_table))
        self.min_pixel_fraction = float(min_pixel_fraction)
        self.false_positive_rate = float(false_positive_rate)
        self.false_negative_rate = float(false_negative_rate)
        self.seed = int(seed)
        self.unknown_ids = unknown_ids
        self._vocabulary = sorted(set(self.table.values()))
        tag_index = {t: i for i, t in enumerate(self._vocabulary)}
        # id -> tag index lookup (-1 = unlabelled, -2 = not in the table), applied to whole images at once
        self._id_to_tag = np.full(MAX_ID + 1, -2, dtype=np.int64)
        self._id_to_tag[0] = -1
        ids = np.fromiter(self.table.keys(), dtype=np.int64)
        self._id_to_tag[ids] = [tag_index[self.table[i]] for i in ids]

    def described_options(self) -> dict:
        return dict(
            source=self.source,
            min_pixel_fraction=self.min_pixel_fraction,
            false_positive_rate=self.false_positive_rate,
            false_negative_rate=self.false_negative_rate,
            seed=self.seed,
        )

    def tag_fractions(self, labels: np.ndarray, path: str | None = None) -> np.ndarray:
        """``(T,)`` per vocabulary tag: pixel share of its instances that pass the size floor."""
        if labels.ndim != 2 or labels.size == 0:
            raise InputError(f"{path or '<labels>'}: label image must be 2-D, got shape {labels.shape}")
        counts = np.bincount(labels.astype(np.int64, copy=False).ravel(), minlength=1)
        present = np.flatnonzero(counts)
        present = present[present > 0]
        tags_of_present = self._id_to_tag[present]
        unknown = present[tags_of_present == -2]
        if unknown.size and self.unknown_ids == "error":
            listed = ", ".join(str(int(i)) for i in unknown[:5])
            raise InputError(
                f"{path or '<labels>'}: label ids {listed} are not in {self.source}; "
                "use the instances.json of the same scene (or unknown_ids='ignore')"
            )
        fractions = counts[present] / float(labels.size)
        keep = (tags_of_present >= 0) & (fractions >= self.min_pixel_fraction)
        return np.bincount(tags_of_present[keep], weights=fractions[keep], minlength=len(self._vocabulary))

    def _noisy(self, fractions: np.ndarray, path: str | None) -> np.ndarray:
        if self.false_positive_rate == 0.0 and self.false_negative_rate == 0.0:
            return fractions
        rng = np.random.default_rng(_stable_seed(self.seed, path or ""))
        draw_fn, draw_fp, draw_conf = rng.random((3, fractions.size))
        shown = fractions > 0
        out = np.where(shown & (draw_fn < self.false_negative_rate), 0.0, fractions)
        low = max(self.min_pixel_fraction, 1e-6)
        fp_conf = low + draw_conf * max(0.05 - low, 0.0)
        return np.where(~shown & (draw_fp < self.false_positive_rate), fp_conf, out)

    def tag_batch(self, inputs: Sequence[TaggerInput]) -> list[TagList]:
        result: list[TagList] = []
        for item in inputs:
            if item.labels is None:
                raise InputError(
                    f"{item.path or '<image>'}: the labels tagger needs a label image (labels/<frame>.png of a scene "
                    "folder)"
                )
            fractions = self._noisy(self.tag_fractions(np.asarray(item.labels), item.path), item.path)
            keep = np.flatnonzero(fractions > 0)
            keep = keep[np.lexsort((keep, -fractions[keep]))]
            result.append([(self._vocabulary[k], float(fractions[k])) for k in keep])
        return result
