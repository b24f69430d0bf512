"""The tag map: viewpoints plus a hash table from each tag to the viewpoints that saw it.

Storage is column-wise and compact, which is the point of the paper (a tag map of a whole scene
is kilobytes): the (tag, viewpoint) pairs are kept sorted by tag, with one int32 viewpoint row
and one float32 confidence (NaN = unknown) per pair, and a dict from tag to its slice.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from tagmap.viewpoints import ViewpointTable


@dataclass(frozen=True)
class TagObservations:
    """The viewpoints (row indices into the map's ViewpointTable) that saw one tag."""

    tag: str
    rows: np.ndarray  # int32
    confidence: np.ndarray  # float32, NaN = unknown


class TagMap:
    def __init__(
        self,
        viewpoints: ViewpointTable,
        tags: Iterable[str] = (),
        viewpoint_ids: Iterable[str] = (),
        confidence: Iterable[float | None] | None = None,
        source: Iterable[str | None] | None = None,
    ) -> None:
        """Build from parallel sequences of (tag, viewpoint_id, confidence[, source]) rows.

        Duplicate (tag, viewpoint) rows keep the highest confidence (and that row's source).
        ``source`` says where a row comes from: None (the tagger) or e.g. ``"inferred"`` (a room
        tag inferred from the viewpoint's objects, ``tagmap.rooms``).
        """
        self.viewpoints = viewpoints
        self.run_hash: str | None = None  # the build that published the map it was loaded from
        tags = np.asarray(list(tags), dtype=object)
        vids = list(viewpoint_ids)
        if len(vids) != len(tags):
            raise ValueError("tags and viewpoint_ids must have the same length")
        rows = viewpoints.rows_of(vids) if len(vids) else np.zeros(0, dtype=np.int64)
        if confidence is None:
            conf = np.full(len(tags), np.nan, dtype=np.float32)
        else:
            conf = np.array([np.nan if c is None else c for c in confidence], dtype=np.float32)
        src = None
        if source is not None:
            given = [None if x is None else str(x) for x in source]
            if len(given) != len(tags):
                raise ValueError("source must have one entry per tag row")
            if any(x is not None for x in given):
                src = np.full(len(tags), None, dtype=object)
                src[:] = given
        self._build(tags, rows, conf, src)

    # --- internal storage ----------------------------------------------------------------
    def _build(self, tags: np.ndarray, rows: np.ndarray, conf: np.ndarray, src: np.ndarray | None = None) -> None:
        if len(tags):
            uniq, codes = np.unique(tags.astype(str), return_inverse=True)
        else:
            uniq, codes = np.array([], dtype=str), np.zeros(0, dtype=np.int64)
        # sort by (tag, row, -confidence with NaN last) and drop duplicate pairs
        conf_key = np.where(np.isnan(conf), np.inf, -conf.astype(np.float64))
        order = np.lexsort((conf_key, rows, codes))
        codes, rows, conf = codes[order], rows[order], conf[order]
        if src is not None:
            src = src[order]
        if len(codes):
            first = np.ones(len(codes), dtype=bool)
            first[1:] = (codes[1:] != codes[:-1]) | (rows[1:] != rows[:-1])
            codes, rows, conf = codes[first], rows[first], conf[first]
            if src is not None:
                src = src[first]
        self._pair_source = src
        self._tag_names: list[str] = [str(t) for t in uniq]
        self._pair_codes = codes.astype(np.int32)
        self._pair_rows = rows.astype(np.int32)
        self._pair_conf = conf.astype(np.float32)
        bounds = np.searchsorted(codes, np.arange(len(uniq) + 1))
        self._slices: dict[str, tuple[int, int]] = {
            t: (int(bounds[i]), int(bounds[i + 1])) for i, t in enumerate(self._tag_names)
        }

    @classmethod
    def from_dict(
        cls, viewpoints: ViewpointTable, tag_to_views: Mapping[str, Mapping[str, float | None] | Iterable[str]]
    ):
        """``{tag: {viewpoint_id: confidence or None}}`` or ``{tag: [viewpoint_id, ...]}``."""
        t, v, c = [], [], []
        for tag, views in tag_to_views.items():
            items = views.items() if isinstance(views, Mapping) else ((vid, None) for vid in views)
            for vid, conf in items:
                t.append(tag)
                v.append(vid)
                c.append(conf)
        return cls(viewpoints, t, v, c)

    # --- queries -------------------------------------------------------------------------
    def __contains__(self, tag: object) -> bool:
        return tag in self._slices

    def __len__(self) -> int:
        """Number of unique tags."""
        return len(self._tag_names)

    @property
    def n_pairs(self) -> int:
        return len(self._pair_rows)

    def unique_tags(self) -> list[str]:
        return list(self._tag_names)

    def tagged_rows(self, kept_only: bool = True) -> np.ndarray:
        """The viewpoint rows with at least one tag, sorted (the kept ones only by default)."""
        rows = np.unique(self._pair_rows) if len(self._pair_rows) else np.zeros(0, dtype=np.int32)
        return rows[self.viewpoints.kept[rows]] if kept_only else rows

    def observations(self, tag: str, kept_only: bool = True) -> TagObservations:
        """The viewpoints that saw ``tag`` (KeyError if the map has no such tag)."""
        a, b = self._slices[tag]
        rows, conf = self._pair_rows[a:b], self._pair_conf[a:b]
        if kept_only:
            keep = self.viewpoints.kept[rows]
            rows, conf = rows[keep], conf[keep]
        return TagObservations(tag, rows, conf)

    def viewpoints_for(self, tag: str, kept_only: bool = True) -> list[str]:
        return [str(self.viewpoints.viewpoint_id[r]) for r in self.observations(tag, kept_only).rows]

    def tag_counts(self, kept_only: bool = True) -> dict[str, int]:
        """Tag -> number of viewpoints, most frequent first (ties by name)."""
        counts = {t: len(self.observations(t, kept_only).rows) for t in self._tag_names}
        counts = {t: n for t, n in counts.items() if n > 0}
        return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))

    def tags_of(self, viewpoint_id: str) -> list[str]:
        row = self.viewpoints.row_of(viewpoint_id)
        return [self._tag_names[c] for c in self._pair_codes[self._pair_rows == row]]

    def sources(self) -> list[str | None]:
        """The source of every pair, in the order of ``pairs()`` (None = the tagger)."""
        if self._pair_source is None:
            return [None] * len(self._pair_rows)
        return list(self._pair_source)

    def tag_sources(self, tag: str) -> set[str | None]:
        """The sources of a tag's rows (``{None}`` for a tagger-only tag)."""
        a, b = self._slices[tag]
        return {None} if self._pair_source is None else set(self._pair_source[a:b])

    def pairs(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """All (tag, viewpoint_id, confidence) rows, sorted by tag then viewpoint row."""
        tags = [self._tag_names[c] for c in self._pair_codes]
        vids = self.viewpoints.viewpoint_id[self._pair_rows] if len(self._pair_rows) else np.array([], dtype=object)
        return tags, vids, self._pair_conf.copy()

    # --- edits (return new maps) --------------------------------------------------------------
    def drop_viewpoints(self, viewpoint_ids: Iterable[str]) -> TagMap:
        """A map without these viewpoints and their tag rows."""
        drop = set(viewpoint_ids)
        missing = drop - set(self.viewpoints.viewpoint_id.tolist())
        if missing:
            raise KeyError(f"no viewpoints {sorted(missing)[:5]} in this map")
        keep = np.array([v not in drop for v in self.viewpoints.viewpoint_id], dtype=bool)
        new_vps = self.viewpoints.select(keep)
        tags, vids, conf = self.pairs()
        sel = np.array([v not in drop for v in vids], dtype=bool)
        src = np.asarray(self.sources(), dtype=object)[sel] if len(sel) else []
        return TagMap(new_vps, np.asarray(tags, dtype=object)[sel], vids[sel], _nan_to_none(conf[sel]), src)

    def merge(self, other: TagMap, prefix_self: str = "", prefix_other: str = "") -> TagMap:
        """Union of two maps of the same scene (same world frame), e.g. two capture sessions.

        Viewpoint ids must not collide; pass prefixes (e.g. ``"s1/"``, ``"s2/"``) when they do.
        """
        a = _prefixed(self, prefix_self)
        b = _prefixed(other, prefix_other)
        clash = set(a.viewpoints.viewpoint_id.tolist()) & set(b.viewpoints.viewpoint_id.tolist())
        if clash:
            raise ValueError(
                f"both maps have viewpoint ids {sorted(clash)[:3]}...; pass prefix_self/prefix_other to merge"
            )
        vps = a.viewpoints.concat(b.viewpoints)
        ta, va, ca = a.pairs()
        tb, vb, cb = b.pairs()
        return TagMap(
            vps,
            list(ta) + list(tb),
            list(va) + list(vb),
            _nan_to_none(np.concatenate([ca, cb])),
            a.sources() + b.sources(),
        )

    # --- memory ---------------------------------------------------------------------------------
    def nbytes(self) -> dict[str, int]:
        """Bytes in memory: viewpoint columns, the (tag, viewpoint) pairs and the tag index."""
        index = sum(len(t.encode()) + 8 + 8 for t in self._tag_names)  # name + two slice bounds
        pairs = self._pair_rows.nbytes + self._pair_conf.nbytes  # codes are derivable from the slices
        vps = self.viewpoints.nbytes()
        return {"viewpoints": vps, "tag_pairs": pairs, "tag_index": index, "total": vps + pairs + index}


def _nan_to_none(conf: np.ndarray) -> list[float | None]:
    return [None if np.isnan(c) else float(c) for c in conf]


def _prefixed(m: TagMap, prefix: str) -> TagMap:
    if not prefix:
        return m
    vps = m.viewpoints.select(np.arange(len(m.viewpoints)))
    vps = type(vps)(**{**{k: getattr(vps, k) for k in _cols()}, "viewpoint_id": [prefix + v for v in vps.viewpoint_id]})
    tags, vids, conf = m.pairs()
    return TagMap(vps, tags, [prefix + v for v in vids], _nan_to_none(conf), m.sources())


def _cols():
    from tagmap.viewpoints import COLUMN_ORDER

    return COLUMN_ORDER
