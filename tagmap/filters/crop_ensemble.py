"""The crop ensemble (paper, Sec. 3; the authors' code): wraps any tagger.

The full image plus centred crops that remove 5 % and 10 % of each border; a tag survives only if
the full image AND every crop report it, with the full image's confidence. All crops of a call go
through the wrapped tagger in one ``tag_batch`` call, so a frame's crops share a forward pass.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

from tagmap.errors import InputError
from tagmap.taggers.base import Tagger, TaggerInput, TagList

DEFAULT_CROP_FRACTIONS = (0.05, 0.10)


def centre_crop_box(width: int, height: int, fraction: float) -> tuple[int, int, int, int]:
    """``(left, top, right, bottom)`` of the centred crop that removes ``fraction`` of each border."""
    dx = int(round(width * fraction))
    dy = int(round(height * fraction))
    return dx, dy, width - dx, height - dy


def crop_input(item: TaggerInput, fraction: float) -> TaggerInput:
    """``item`` cropped by ``fraction`` on every border (its label image too, when present)."""
    h, w = item.image.shape[:2]
    left, top, right, bottom = centre_crop_box(w, h, fraction)
    labels = None
    if item.labels is not None:
        if item.labels.shape[:2] != (h, w):
            raise InputError(
                f"{item.path or '<image>'}: label image {item.labels.shape[:2]} and image {(h, w)} differ in size"
            )
        labels = item.labels[top:bottom, left:right]
    return TaggerInput(image=item.image[top:bottom, left:right], labels=labels, path=item.path)


@contextlib.contextmanager
def _scaled_batch_size(tagger: Tagger, factor: int) -> Iterator[None]:
    """Let a tagger with a ``batch_size`` take ``factor`` times as many images per forward pass,
    so the full image and its crops of one frame always share a batch."""
    original = getattr(tagger, "batch_size", None)
    if not isinstance(original, int) or isinstance(original, bool):
        yield
        return
    setattr(tagger, "batch_size", original * factor)  # noqa: B010 (not every Tagger has it)
    try:
        yield
    finally:
        setattr(tagger, "batch_size", original)  # noqa: B010


class CropEnsemble(Tagger):
    """Keep a tag only when the full image and every centred crop report it (paper's ensemble).

    ``tag_batch`` hands the wrapped tagger ``(1 + len(crop_fractions)) * N`` inputs in one call,
    frame by frame (full image, then its crops) and, if the tagger has a ``batch_size``,
    multiplies it for the call so that each forward pass holds whole frames.
    """

    name = "crop-ensemble"
    version = "1"

    def __init__(self, tagger: Tagger, crop_fractions: Sequence[float] = DEFAULT_CROP_FRACTIONS) -> None:
        super().__init__(device=getattr(tagger, "device", "cpu"))
        fractions = tuple(float(f) for f in crop_fractions)
        if not fractions or any(not 0.0 < f < 0.5 for f in fractions):
            raise InputError(f"crop fractions must be in (0, 0.5), got {crop_fractions}")
        self.tagger = tagger
        self.crop_fractions = fractions

    @property
    def tagger_id(self) -> str:
        return f"{self.tagger.tagger_id}+crops({','.join(f'{f:g}' for f in self.crop_fractions)})"

    @property
    def batch_size(self) -> int | None:
        return getattr(self.tagger, "batch_size", None)

    @property
    def vocabulary(self) -> list[str]:
        return self.tagger.vocabulary

    def describe(self) -> dict:
        d = self.tagger.describe()
        d.update(
            id=self.tagger_id, crop_ensemble={"crop_fractions": list(self.crop_fractions), "rule": "full AND all crops"}
        )
        return d

    def _expand(self, inputs: Sequence[TaggerInput]) -> list[TaggerInput]:
        """Each frame, then its crops; a crop is an input of its own, ``path#crop0.05``: the labels
        tagger seeds its noise by path, so each crop draws its own false positives as a real
        tagger's hallucinations differ between crops (why the paper's ensemble raises precision)."""
        expanded: list[TaggerInput] = []
        for item in inputs:
            expanded.append(item)
            for f in self.crop_fractions:
                crop = crop_input(item, f)
                if item.path is not None:
                    crop = TaggerInput(crop.image, crop.labels, f"{item.path}#crop{f:g}")
                expanded.append(crop)
        return expanded

    def _combine(self, n_inputs: int, tagged: list[TagList]) -> list[TagList]:
        views_per_frame = 1 + len(self.crop_fractions)
        if len(tagged) != n_inputs * views_per_frame:
            raise RuntimeError(
                f"{self.tagger.tagger_id} returned {len(tagged)} results for {n_inputs * views_per_frame} inputs"
            )
        result: list[TagList] = []
        for k in range(n_inputs):
            full, *crops = tagged[k * views_per_frame : (k + 1) * views_per_frame]
            agreed = set.intersection(*({t for t, _ in c} for c in crops)) if crops else set()
            result.append([(t, c) for t, c in full if t in agreed])
        return result

    def tag_batch(self, inputs: Sequence[TaggerInput]) -> list[TagList]:
        views_per_frame = 1 + len(self.crop_fractions)
        with _scaled_batch_size(self.tagger, views_per_frame):
            tagged = self.tagger.tag_batch(self._expand(inputs))
        return self._combine(len(inputs), tagged)

    def prepare_batch(self, inputs: Sequence[TaggerInput], pass_size: int | None = None) -> Any:
        """The wrapped tagger's preparation of every frame and its crops, with forward passes of
        whole frames (``pass_size`` frames, default the tagger's ``batch_size``), as ``tag_batch``."""
        views_per_frame = 1 + len(self.crop_fractions)
        expanded = self._expand(inputs)
        if not _prepares(self.tagger):  # run_prepared calls its tag_batch with the scaled batch size
            return len(inputs), self.tagger.prepare_batch(expanded)
        size = pass_size or getattr(self.tagger, "batch_size", None)
        if isinstance(size, int) and not isinstance(size, bool):
            return len(inputs), self.tagger.prepare_batch(expanded, pass_size=size * views_per_frame)
        return len(inputs), self.tagger.prepare_batch(expanded)

    def run_prepared(self, prepared: Any) -> list[TagList]:
        n_inputs, inner = prepared
        if _prepares(self.tagger):
            return self._combine(n_inputs, self.tagger.run_prepared(inner))
        with _scaled_batch_size(self.tagger, 1 + len(self.crop_fractions)):
            return self._combine(n_inputs, self.tagger.run_prepared(inner))


def _prepares(tagger: Tagger) -> bool:
    """Whether ``tagger`` has its own ``prepare_batch`` (its passes are fixed there)."""
    return type(tagger).prepare_batch is not Tagger.prepare_batch
