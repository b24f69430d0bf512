"""Input readers, found by name through the ``tagmap.readers`` entry-point group.

Each reader converts one source format into a ``FrameTable`` at the edge: it only parses and
converts (poses to camera-to-world OpenCV metres, intrinsics to pinhole in COLMAP's pixel
convention, undistortion to PINHOLE); ``tagmap.ingest`` picks the reader (``--input-format``, or
the first whose ``detect`` recognises the folder, in ``order``) and validates the frames.

Built-ins (declared in pyproject.toml, like the taggers): ``scene_folder``, ``nerfstudio``,
``colmap``, ``scannet`` (SensReader export), ``scannet_mmdet3d``, ``stray`` (Stray Scanner),
``7scenes``, ``nyu`` (slambook2), ``tum``, ``replica`` (NICE-SLAM), ``hloc`` and
``image_folder`` (the fallback). A third-party package adds a format
by declaring an entry point in the same group naming a :class:`Reader`. The input-format choices
of the pipeline and the CLI are these names (one list). See docs/inputs.md.

Standard library only: a reader's module is imported when it is used.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from tagmap.errors import InputError, TagmapError
from tagmap.plugins import entry_point, registered

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

    from tagmap.frames import FrameTable

ENTRY_POINT_GROUP = "tagmap.readers"
# how 7-Scenes-style pose files store poses (docs/conventions.md; IngestOptions.pose_convention)
POSE_CONVENTIONS = ("camera_to_world", "world_to_camera")


@dataclass(frozen=True)
class ReadRequest:
    """What the user said about the input; a reader uses what applies to its format."""

    depth_scale: float | None = None
    pose_convention: str | None = None
    intrinsics_file: str | Path | None = None
    undistort_dir: str | Path | None = None
    images_dir: str | Path | None = None
    work_dir: str | Path | None = None  # where a reader may write derived files (decoded video frames)
    stride: int = 1  # frame selection, for readers that apply it themselves (``selection_applied``)
    max_frames: int | None = None


@dataclass(frozen=True)
class Reader:
    """One input format: ``detect(folder)`` says whether a folder holds it (cheap, no decoding),
    ``read(folder, request)`` returns its frames. Detection tries readers by ``order`` (lower
    first); the image folder reader, which takes any folder, comes last."""

    name: str
    read: Callable[[Path, ReadRequest], FrameTable]
    detect: Callable[[Path], bool]
    order: int = 50


def available_readers() -> dict[str, EntryPoint]:
    """Every registered reader name -> its entry point (not loaded), sorted by name."""
    return registered(ENTRY_POINT_GROUP)


def reader_names() -> tuple[str, ...]:
    return tuple(available_readers())


def get_reader(name: str) -> Reader:
    """The reader registered under ``name``; one line listing the formats for an unknown one."""
    ep = entry_point(ENTRY_POINT_GROUP, name, f"input format {name!r} is unknown; use auto or one of ")
    try:
        reader = ep.load()
    except (ImportError, AttributeError) as exc:
        raise TagmapError(f"reader {name!r} ({ep.value}) could not be loaded: {exc}") from exc
    if not isinstance(reader, Reader):
        raise TagmapError(f"reader {name!r}: entry point {ep.value} is not a tagmap.readers.Reader")
    return reader


def detect_format(scene_dir: Path) -> str:
    """The input format of a folder: the first reader (by ``order``) that recognises it."""
    readers = sorted((get_reader(n) for n in available_readers()), key=lambda r: (r.order, r.name))
    for reader in readers:
        if reader.detect(Path(scene_dir)):
            return reader.name
    raise InputError(f"{scene_dir}: no reader recognises this folder; pass --input-format")
