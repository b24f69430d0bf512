"""The tagger interface.

A tagger takes a batch of images and returns, per image, (tag, confidence) pairs. It declares a
stable id and version (written to the manifest), its vocabulary and its device. Taggers are
found by name through the ``tagmap.taggers`` entry-point group (see docs/taggers.md); every
entry point names a ``Tagger`` subclass whose constructor takes keyword options only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    import numpy as np


@dataclass
class TaggerInput:
    """One image to tag.

    image:  RGB, uint8, shape (H, W, 3).
    labels: optional per-pixel instance ids, uint16 (H, W), 0 = none (labels tagger).
    path:   where the image came from, for messages and reports.
    """

    image: np.ndarray
    labels: np.ndarray | None = None
    path: str | None = None


TagList = list[tuple[str, float]]


class Tagger:
    """Base class. Subclasses set ``name`` and ``version`` and implement ``tag_batch``."""

    name: ClassVar[str] = "base"
    version: ClassVar[str] = "0"
    # tagging option (a ``TaggingOptions`` field, a Luigi parameter) -> constructor keyword
    OPTION_KEYWORDS: ClassVar[Mapping[str, str]] = {"tagger_device": "device"}
    # whether a missing checkpoint is looked up in the model store (``tagmap models``)
    uses_model_store: ClassVar[bool] = False

    def __init__(self, device: str = "cpu") -> None:
        self.device = device

    @classmethod
    def option_keywords(cls, options: Any) -> dict[str, Any]:
        """The constructor keywords that the tagging options ``options`` (``TaggingOptions``, or any
        object with its field names) set for this tagger: ``OPTION_KEYWORDS`` of the fields that
        are set (unset = the constructor's default)."""
        values = {kw: getattr(options, field, None) for field, kw in cls.OPTION_KEYWORDS.items()}
        return {kw: v for kw, v in values.items() if v not in (None, "")}

    @classmethod
    def from_options(cls, options: Any, **more: Any) -> Tagger:
        """This tagger as the tagging options describe it; ``more`` (what the options do not hold:
        a scene's instances, a registered model's files) adds to or overrides their keywords."""
        return cls(**{**cls.option_keywords(options), **more})

    @property
    def tagger_id(self) -> str:
        """Stable id written to the manifest, e.g. ``efficientnet-lite0@1``."""
        return f"{self.name}@{self.version}"

    @property
    def vocabulary(self) -> list[str]:
        """Every tag this tagger can emit: a tagger with a fixed list sets ``self._vocabulary``,
        others override this."""
        fixed = getattr(self, "_vocabulary", None)
        if fixed is None:
            raise NotImplementedError
        return list(fixed)

    def tag_batch(self, inputs: Sequence[TaggerInput]) -> list[TagList]:
        """Per input, the (tag, confidence) pairs it fires, confidence in [0, 1].

        Model taggers split ``inputs`` into forward passes of ``self.batch_size`` images, read at
        call time: ``filters.CropEnsemble`` scales it so that one pass holds whole frames.
        """
        raise NotImplementedError

    # --- two phases, so a pipeline can prepare batch k+1 while batch k runs (issue 12) ------------
    def prepare_batch(self, inputs: Sequence[TaggerInput], pass_size: int | None = None):
        """The CPU work of ``tag_batch`` that needs no model (decoding is the caller's): resizing,
        cropping, normalising. Thread-safe; returns what ``run_prepared`` takes. ``pass_size``:
        inputs per forward pass (default ``self.batch_size`` where the tagger has one).
        Default: nothing to prepare."""
        return list(inputs)

    def run_prepared(self, prepared) -> list[TagList]:
        """``tag_batch``'s result from ``prepare_batch``'s output: ``run_prepared(prepare_batch(x))
        == tag_batch(x)``."""
        return self.tag_batch(prepared)

    def describe(self) -> dict:
        """JSON-serialisable description for the manifest (id, version, options)."""
        return {
            "name": self.name,
            "version": self.version,
            "id": self.tagger_id,
            "device": self.device,
            **self.described_options(),
        }

    def described_options(self) -> dict:
        """The tagger's own settings in ``describe`` (after name, version, id and device)."""
        return {}
