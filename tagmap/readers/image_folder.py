"""A plain folder of images (``images/``, ``rgb/``, ``color/`` or the folder itself), optionally with ``depth/``.

Depth images have the same stems as the images (``depth/0001.png`` for ``images/0001.jpg``).
Intrinsics come from ``intrinsics_file`` (``--intrinsics``; one camera for all images, the size
scaled per image when it differs with the same aspect ratio), else SfM estimates them. Poses always
come from SfM.
"""

from __future__ import annotations

from pathlib import Path

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import DEPTH_EXTENSIONS, image_size, input_description, list_images, read_intrinsics_file

IMAGE_SUBFOLDERS = ("images", "rgb", "color")


def read_image_folder(
    scene_dir: str | Path,
    intrinsics_file: str | Path | None = None,
    depth_scale: float | None = None,
    subfolders: tuple[str, ...] = IMAGE_SUBFOLDERS,
    layout: str = "image folder",
    source_format: str = "image_folder",
) -> FrameTable:
    """Images of the first of ``subfolders`` that holds any (else the folder itself)."""
    scene = Path(scene_dir).resolve()
    if not scene.is_dir():
        raise InputError(f"{scene}: scene folder not found; pass an existing folder of images")
    image_dir = next((scene / sub for sub in subfolders if list_images(scene / sub)), scene)
    images = list_images(image_dir)
    if not images:
        looked = ", ".join([str(scene), *(f"{sub}/" for sub in subfolders)])
        raise InputError(
            f"{scene}: no images (.jpg/.png/...) found; looked in {looked}; put the images in one of these folders "
            f"or pick another --input-format (docs/inputs.md)"
        )
    depth_dir = scene / "depth"
    depth_by_stem: dict[str, Path] = {}
    if depth_dir.is_dir():
        for p in depth_dir.iterdir():
            if p.suffix.lower() in DEPTH_EXTENSIONS and not p.name.startswith("."):
                depth_by_stem.setdefault(p.stem, p)
    intr = None
    if intrinsics_file is not None:
        intr = read_intrinsics_file(intrinsics_file, *image_size(images[0]))
    frames = []
    for img in images:
        k = intr
        if intr is not None:
            w, h = image_size(img)
            if (w, h) != (intr.width, intr.height):
                if abs(w / h - intr.width / intr.height) > 1e-3:
                    raise InputError(
                        f"{img}: size {w}x{h} does not match the intrinsics' {intr.width}x{intr.height} aspect ratio; "
                        f"fix {intrinsics_file} or resize the image"
                    )
                k = intr.scaled(w, h)
        depth = depth_by_stem.get(img.stem)
        frames.append(
            Frame(frame_id=img.stem, image_path=str(img), depth_path=str(depth) if depth else None, intrinsics=k)
        )
    if depth_by_stem and not all(f.depth_path for f in frames):
        missing = next(f for f in frames if not f.depth_path)
        raise InputError(
            f"{depth_dir}: no depth image for {Path(missing.image_path).name}; add depth/{missing.frame_id}.png or "
            "remove depth/"
        )
    where = "./" if image_dir == scene else f"{image_dir.name}/"
    return FrameTable(
        frames=frames,
        source_format=source_format,
        depth_scale=depth_scale if depth_by_stem else None,  # None: ingest picks it from the file type
        pose_convention=None,
        scene_dir=str(scene),
        extra={
            "intrinsics_file": str(intrinsics_file) if intrinsics_file else None,
            "input": input_description(
                layout,
                "SfM",
                "--intrinsics-file" if intrinsics_file else "SfM",
                "depth/ (same stems)" if depth_by_stem else "none",
                images=f"{where} ({len(images)})",
            ),
        },
    )


READER = Reader(
    "image_folder",
    read=lambda scene, req: read_image_folder(scene, intrinsics_file=req.intrinsics_file, depth_scale=req.depth_scale),
    detect=lambda scene: True,  # any folder: the fallback, tried last
    order=1000,
)
