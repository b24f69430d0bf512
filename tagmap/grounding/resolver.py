"""The tag resolver: what a word means in a map's vocabulary. One module for the tools, the CLI,
the MCP server and the offline baseline.

``resolve(text)``:

1. an exact match after normalisation (case, surrounding and repeated spaces, ``_`` as a space)
   returns that tag (``method: "exact"``);
2. else the tag nearest by meaning (cosine of all-MiniLM-L6-v2 embeddings) is used when the cosine
   is at least ``SNAP_THRESHOLD`` (``method: "meaning"``; results then carry ``requested`` and
   ``used``);
3. else nothing is used: ``nearest`` lists the closest tags by meaning, best first.

``SNAP_THRESHOLD = 0.80`` was chosen from measured pairs: synonyms and spelling variants score
above it (sofa/couch 0.86, toilet/toilet bowl 0.85, stairs/stairwell 0.84, barbeque grill/barbecue
grill 0.83, fire extinguisher/extinguisher 0.87, refrigerator/fridge 0.96, tv/television 0.96),
while related but different things stay below (table/side table 0.77, kitchen/kitchen cabinet
0.73, chair/armchair 0.73, cup/mug 0.71, bed/bedroom 0.70, fridge/printer 0.31).

Tag embeddings come from the package's shipped embeddings where it has the name
(``tagmap.grounding.embedding.Shipped``: every tag name the knowledge tables know), else from the model,
and are cached in the map's cache folder (``tagmap.grounding.paths``) as
``tag_embeddings-<model id>-<tag-list hash>.npy``: a new model or a changed tag list makes a new
file; a cache that does not load is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SNAP_THRESHOLD = 0.80
N_NEAREST = 5

log = logging.getLogger("tagmap")


def normalise(text: str) -> str:
    return " ".join(str(text).replace("_", " ").lower().split())


@dataclass
class Resolution:
    """How one requested word maps onto the vocabulary (``used`` None: no tag fits)."""

    requested: str
    used: str | None
    method: str | None  # "exact" | "meaning" | None
    score: float | None = None
    nearest: list[tuple[str, float]] = field(default_factory=list)

    @property
    def found(self) -> bool:
        return self.used is not None

    @property
    def snapped(self) -> bool:
        return self.method == "meaning"

    def nearest_tags(self) -> list[str]:
        return [t for t, _ in self.nearest]


def tag_list_hash(tags: Sequence[str]) -> str:
    return hashlib.sha256(json.dumps(sorted(tags)).encode()).hexdigest()[:16]


class TagResolver:
    """Exact, then by-meaning lookups in one vocabulary (tags in the order given: most-seen first)."""

    def __init__(
        self, tags: Sequence[str], cache_dir: str | os.PathLike | Callable[[], Path] | None = None, model=None
    ) -> None:
        """``cache_dir``: where embeddings are cached (a folder, or a function giving it, called on
        the first cache access so that exact lookups create nothing), None for memory only."""
        self.tags = list(dict.fromkeys(str(t) for t in tags))
        self._set = set(self.tags)
        self._norm: dict[str, str] = {}
        for t in self.tags:
            self._norm.setdefault(normalise(t), t)
        self._cache_dir_src = cache_dir
        self._cache_dir: Path | None = None
        self._model = model
        self._emb: np.ndarray | None = None

    # --- the model and the embeddings ---------------------------------------------------------------
    @property
    def model(self):
        if self._model is None:
            from tagmap.grounding.embedding import shared_model

            self._model = shared_model()
        return self._model

    @property
    def cache_dir(self) -> Path | None:
        if self._cache_dir is None and self._cache_dir_src is not None:
            src = self._cache_dir_src
            self._cache_dir = Path(src() if callable(src) else src)
        return self._cache_dir

    def cache_path(self) -> Path | None:
        if self.cache_dir is None:
            return None
        return self.cache_dir / f"tag_embeddings-{self.model.model_id}-{tag_list_hash(self.tags)}.npy"

    @property
    def embeddings(self) -> np.ndarray:
        """(n_tags, 384) unit rows in ``self.tags`` order (cached on disk, sorted-tag order)."""
        if self._emb is not None:
            return self._emb
        order = sorted(range(len(self.tags)), key=lambda i: self.tags[i])
        path = self.cache_path()
        sorted_emb = None
        if path is not None and path.is_file():
            try:
                a = np.load(path, allow_pickle=False)
                if a.shape == (len(self.tags), self.model.hidden) and a.dtype == np.float32:
                    sorted_emb = a
            except (OSError, ValueError):
                sorted_emb = None
            if sorted_emb is None:
                log.warning("%s: unreadable embedding cache; recomputing it", path)
        if sorted_emb is None:  # the names the package ships embeddings of are not embedded again
            encode = getattr(self.model, "encode_known", self.model.encode)
            sorted_emb = encode([self.tags[i] for i in order])
            if path is not None:
                self._write_cache(path, sorted_emb)
        emb = np.empty_like(sorted_emb)
        emb[order] = sorted_emb
        self._emb = emb
        return emb

    @staticmethod
    def _write_cache(path: Path, a: np.ndarray) -> None:
        from tagmap.mapdir.atomic import atomic_path

        try:
            with atomic_path(path, suffix=".npy") as tmp:
                np.save(tmp, a, allow_pickle=False)
        except OSError as exc:  # a cache is an optimisation: say so and go on
            log.warning("%s: could not write the embedding cache (%s)", path, exc)

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        return self.model.encode(list(texts))

    # --- lookups -----------------------------------------------------------------------------------------
    def exact(self, text: str) -> str | None:
        if text in self._set:
            return text
        return self._norm.get(normalise(text))

    def scores(self, text: str) -> np.ndarray:
        """Cosine of ``text`` with every tag (``self.tags`` order)."""
        if not self.tags:
            return np.zeros(0, dtype=np.float32)
        return self.embeddings @ self.encode([text])[0]

    def nearest(self, text: str, k: int = N_NEAREST) -> list[tuple[str, float]]:
        """The ``k`` tags nearest by meaning, best first, with their cosines."""
        s = self.scores(text)
        idx = np.argsort(-s, kind="stable")[: max(0, int(k))]
        return [(self.tags[i], round(float(s[i]), 4)) for i in idx]

    def resolve(self, text: str, k: int = N_NEAREST) -> Resolution:
        hit = self.exact(text)
        if hit is not None:
            return Resolution(str(text), hit, "exact", 1.0)
        if not normalise(text):  # nothing to compare by meaning: suggest the most-seen tags
            return Resolution(str(text), None, None, None, [(t, 0.0) for t in self.tags[: max(0, int(k))]])
        near = self.nearest(text, k)
        if near and near[0][1] >= SNAP_THRESHOLD:
            return Resolution(str(text), near[0][0], "meaning", near[0][1], near)
        return Resolution(str(text), None, None, near[0][1] if near else None, near)
