"""hloc's dataset layout: the mapping images in ``mapping/`` (query images in ``query/`` are for
localization and are not part of the map).

Layout (cvg/Hierarchical-Localization ``datasets/<name>/``, e.g. ``datasets/sacre_coeur/``):
``mapping/*.jpg``, optional ``query/``. There are no poses (SfM estimates them; hloc's own
``outputs/sfm`` model, when it is there, is read by the ``colmap`` reader first) and no
intrinsics (``--intrinsics-file`` or SfM, per image camera for internet photos). An optional
``depth/`` beside ``mapping/`` with the same stems is used as for an image folder.
"""

from __future__ import annotations

from pathlib import Path

from tagmap.frames import FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import list_images

LAYOUT = "hloc"


def is_hloc(scene: Path) -> bool:
    return bool(list_images(scene / "mapping"))


def read_hloc(scene_dir: str | Path, intrinsics_file=None, depth_scale=None) -> FrameTable:
    from tagmap.readers.image_folder import read_image_folder

    table = read_image_folder(
        scene_dir, intrinsics_file, depth_scale, subfolders=("mapping",), layout=LAYOUT, source_format="hloc"
    )
    query = Path(table.scene_dir or scene_dir) / "query"
    if list_images(query):
        table.extra["input"]["note"] = f"query/ ({len(list_images(query))} images) left out: hloc's query images"
    return table


READER = Reader(
    "hloc",
    read=lambda scene, req: read_hloc(scene, req.intrinsics_file, req.depth_scale),
    detect=is_hloc,
    order=48,
)
