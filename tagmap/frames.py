"""The canonical frame table: what the ingest stage hands to every later stage.

Every input format (image folder, COLMAP model, 7-Scenes RGB-D, nerfstudio, label-carrying scene
folder) is converted at the reader edge into one ``FrameTable``: per frame an absolute image path,
optional depth and label paths, an optional camera-to-world pose (OpenCV axes, metres) and
optional pinhole intrinsics (COLMAP pixel convention), plus table-wide metadata (source format,
depth scale, depth cap, pose convention, world up, instances and mesh paths). Frames that were
dropped (``skip_bad_frames``) are kept in ``dropped`` with their reason, so the manifest can say
why a frame is missing.

The table is plain data; ``to_json``/``from_json`` round-trip it exactly (the Luigi ingest stage
writes it atomically with ``write_frame_table``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError
from tagmap.mapdir.atomic import write_text_atomic
from tagmap.viewpoints import Intrinsics

FRAME_TABLE_FORMAT = "tagmap-frame-table"
FRAME_TABLE_VERSION = 1


@dataclass
class Frame:
    """One input image and what is known about it.

    frame_id:    stable id, unique in the table (file stem for most readers).
    image_path:  absolute path of the RGB image (undistorted, pinhole).
    depth_path:  absolute path of the depth image (metres = stored value / depth_scale), or None.
    labels_path: absolute path of a uint16 instance-id image, or None.
    T_world_cam: camera-to-world 4x4 (OpenCV axes, metres), or None when SfM must estimate it.
    intrinsics:  pinhole intrinsics of the RGB image, or None when SfM must estimate them.
    """

    frame_id: str
    image_path: str
    depth_path: str | None = None
    labels_path: str | None = None
    T_world_cam: np.ndarray | None = None
    intrinsics: Intrinsics | None = None

    def __post_init__(self) -> None:
        self.frame_id = str(self.frame_id)
        self.image_path = str(self.image_path)
        if self.T_world_cam is not None:
            self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64).reshape(4, 4)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_id": self.frame_id,
            "image_path": self.image_path,
            "depth_path": self.depth_path,
            "labels_path": self.labels_path,
            "T_world_cam": None if self.T_world_cam is None else [float(v) for v in self.T_world_cam.reshape(16)],
            "intrinsics": None if self.intrinsics is None else _intrinsics_to_dict(self.intrinsics),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Frame:
        intr = d.get("intrinsics")
        pose = d.get("T_world_cam")
        return cls(
            frame_id=d["frame_id"],
            image_path=d["image_path"],
            depth_path=d.get("depth_path"),
            labels_path=d.get("labels_path"),
            T_world_cam=None if pose is None else np.asarray(pose, dtype=np.float64).reshape(4, 4),
            intrinsics=None
            if intr is None
            else Intrinsics(
                float(intr["fx"]),
                float(intr["fy"]),
                float(intr["cx"]),
                float(intr["cy"]),
                int(intr["width"]),
                int(intr["height"]),
            ),
        )


def _intrinsics_to_dict(k: Intrinsics) -> dict[str, Any]:
    return {
        "fx": float(k.fx),
        "fy": float(k.fy),
        "cx": float(k.cx),
        "cy": float(k.cy),
        "width": int(k.width),
        "height": int(k.height),
    }


@dataclass
class DroppedFrame:
    """A frame left out by ``skip_bad_frames``: which file and why."""

    frame_id: str
    path: str
    reason: str


@dataclass
class FrameTable(Sequence[Frame]):
    """Frames in capture order plus the metadata every later stage needs.

    source_format:   the reader's name ("image_folder", "colmap", "7scenes", "nerfstudio", "scene_folder", "nyu",
                     "tum", "replica", "hloc", "scannet", "scannet_mmdet3d", "stray").
    depth_scale:     stored depth value per metre (1000 for millimetre PNGs, 1 for float metres).
    depth_max_m:     depth readings beyond this are treated as invalid (None: no cap).
    pose_convention: how the source stored its poses before conversion (recorded for the manifest).
    world_up:        world up vector when known (ground truth / gravity), else None (SfM frame).
    instances_path:  instances.json of a label-carrying scene folder, else None.
    mesh_path:       ground-truth or given mesh, else None.
    scene_dir:       the input folder (absolute).
    dropped:         frames skipped as bad, with reasons.
    extra:           reader-specific JSON-serialisable notes (e.g. COLMAP model path, undistortion).
    """

    frames: list[Frame] = field(default_factory=list)
    source_format: str = "unknown"
    depth_scale: float | None = None
    depth_max_m: float | None = None
    pose_convention: str | None = None
    world_up: list[float] | None = None
    instances_path: str | None = None
    mesh_path: str | None = None
    scene_dir: str | None = None
    dropped: list[DroppedFrame] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    # --- sequence protocol ------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self.with_frames(self.frames[i])
        return self.frames[i]

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    # --- queries ------------------------------------------------------------------------------
    @property
    def frame_ids(self) -> list[str]:
        return [f.frame_id for f in self.frames]

    def by_id(self, frame_id: str) -> Frame:
        for f in self.frames:
            if f.frame_id == frame_id:
                return f
        raise KeyError(f"no frame {frame_id!r} in this frame table")

    @property
    def has_poses(self) -> bool:
        """True when every frame has a pose (SfM can be skipped)."""
        return bool(self.frames) and all(f.T_world_cam is not None for f in self.frames)

    @property
    def has_intrinsics(self) -> bool:
        return bool(self.frames) and all(f.intrinsics is not None for f in self.frames)

    @property
    def has_depth(self) -> bool:
        """True when every frame has a depth image."""
        return bool(self.frames) and all(f.depth_path is not None for f in self.frames)

    @property
    def has_labels(self) -> bool:
        return bool(self.frames) and all(f.labels_path is not None for f in self.frames)

    def poses(self) -> dict[str, np.ndarray]:
        return {f.frame_id: f.T_world_cam for f in self.frames if f.T_world_cam is not None}

    def intrinsics(self) -> dict[str, Intrinsics]:
        return {f.frame_id: f.intrinsics for f in self.frames if f.intrinsics is not None}

    def with_frames(self, frames: Sequence[Frame], **changes: Any) -> FrameTable:
        """A copy of the metadata with other frames (and optionally other metadata)."""
        kwargs = {name: getattr(self, name) for name in _META_FIELDS}
        kwargs["dropped"] = list(self.dropped)
        kwargs["extra"] = dict(self.extra)
        kwargs.update(changes)
        return FrameTable(frames=list(frames), **kwargs)

    def metadata(self) -> dict[str, Any]:
        """Table-wide metadata, for the manifest."""
        d = {name: getattr(self, name) for name in _META_FIELDS}
        d["n_frames"] = len(self.frames)
        d["n_dropped"] = len(self.dropped)
        return d

    # --- serialisation ------------------------------------------------------------------------
    def to_json(self) -> str:
        doc = {
            "format": FRAME_TABLE_FORMAT,
            "version": FRAME_TABLE_VERSION,
            **{name: getattr(self, name) for name in _META_FIELDS},
            "extra": self.extra,
            "dropped": [vars(d) for d in self.dropped],
            "frames": [f.to_dict() for f in self.frames],
        }
        return json.dumps(doc, indent=1)

    @classmethod
    def from_json(cls, text: str, path: str | os.PathLike = "<frame table>") -> FrameTable:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}: not a valid frame table JSON ({e}); re-run the ingest stage") from None
        if doc.get("format") != FRAME_TABLE_FORMAT:
            raise InputError(
                f"{path}: not a tagmap frame table (format {doc.get('format')!r}); re-run the ingest stage"
            )
        if int(doc.get("version", 0)) > FRAME_TABLE_VERSION:
            raise InputError(
                f"{path}: frame table version {doc['version']} is newer than this tagmap reads; upgrade tagmap"
            )
        return cls(
            frames=[Frame.from_dict(f) for f in doc["frames"]],
            dropped=[DroppedFrame(**d) for d in doc.get("dropped", [])],
            extra=doc.get("extra", {}),
            **{name: doc.get(name) for name in _META_FIELDS},
        )


_META_FIELDS = (
    "source_format",
    "depth_scale",
    "depth_max_m",
    "pose_convention",
    "world_up",
    "instances_path",
    "mesh_path",
    "scene_dir",
)


def cameras_of(
    frames: Sequence[Frame],
    poses: Mapping[str, np.ndarray] | None = None,
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Intrinsics]]:
    """Per frame id the pose and intrinsics to use: ``poses`` / ``intrinsics`` where given (copied),
    else the frames' own (frames without one are left out)."""
    return (
        dict(poses) if poses is not None else {f.frame_id: f.T_world_cam for f in frames if f.T_world_cam is not None},
        (
            dict(intrinsics)
            if intrinsics is not None
            else {f.frame_id: f.intrinsics for f in frames if f.intrinsics is not None}
        ),
    )


def write_frame_table(path: str | os.PathLike, table: FrameTable) -> Path:
    """Write the table as JSON atomically."""
    write_text_atomic(path, table.to_json())
    return Path(path)


def read_frame_table(path: str | os.PathLike) -> FrameTable:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: frame table not found; run the ingest stage first")
    return FrameTable.from_json(p.read_text(), path=p)
