"""SfM step 1: SIFT features into the COLMAP database; known intrinsics become PINHOLE priors.

Cameras (``sfm_camera_mode`` ``auto``, intrinsics unknown): one camera per group of images in one
folder that share an image size and carry the same EXIF camera (make, model, focal length) or
none (``camera_groups``). Left to COLMAP's own AUTO mode, images without EXIF (PNG frames of a
video, NYU's) each got a camera of their own, and SfM estimated one focal length per frame
(1195-12974 px on NYU's dining room, true 518). Images are imported into the database in name
order before the features are extracted on all cores, so image ids are the same on every run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from tagmap.frames import Frame, FrameTable

MAX_NUM_FEATURES = 8192


@dataclass(frozen=True)
class Cameras:
    """How the frames' cameras enter SfM: ``known`` when every frame has intrinsics (PINHOLE,
    fixed), ``shared`` when they are all the same (one camera)."""

    known: bool
    shared: bool


def known_cameras(frames: FrameTable) -> Cameras:
    intr = [f.intrinsics for f in frames]
    given = [k for k in intr if k is not None]
    known = len(given) == len(intr)
    shared = known and len({(k.fx, k.fy, k.cx, k.cy, k.width, k.height) for k in given}) == 1
    return Cameras(known, shared)


def exif_camera(path: str | Path) -> tuple[str, str, float] | None:
    """(make, model, focal length in mm) from an image's EXIF, or None when it has none."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            focal = exif.get_ifd(0x8769).get(37386)  # ExifIFD FocalLength
    except (OSError, ValueError, SyntaxError):
        return None
    make, model = str(exif.get(271, "")).strip(), str(exif.get(272, "")).strip()
    try:
        focal_mm = round(float(focal), 3) if focal is not None else 0.0
    except (TypeError, ValueError, ZeroDivisionError):
        focal_mm = 0.0
    if not make and not model and not focal_mm:
        return None
    return make, model, focal_mm


def camera_groups(image_root: Path, names: Sequence[str]) -> list[list[str]]:
    """Image names grouped by one camera: same folder, same size, same EXIF camera or none."""
    from tagmap.readers.common import image_size

    groups: dict[tuple, list[str]] = {}
    for name in names:
        path = image_root / name
        key = (str(Path(name).parent), image_size(path), exif_camera(path))
        groups.setdefault(key, []).append(name)
    return list(groups.values())


def extract_features(
    database: Path,
    image_root: Path,
    names: Sequence[str],
    frame_of_name: Mapping[str, Frame],
    cameras: Cameras,
    camera_mode: str,
    max_image_size: int,
) -> list[list[str]]:
    """SIFT on images downscaled to ``max_image_size`` (keypoints in full-size pixels); returns
    the images of each camera (module docstring)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    if cameras.known:
        reader.camera_model = "PINHOLE"
        if cameras.shared:
            k = next(iter(frame_of_name.values())).intrinsics
            assert k is not None  # known: every frame has intrinsics
            reader.camera_params = f"{k.fx},{k.fy},{k.cx},{k.cy}"
    auto = (
        pycolmap.CameraMode.SINGLE
        if cameras.shared
        else (pycolmap.CameraMode.PER_IMAGE if cameras.known else pycolmap.CameraMode.AUTO)
    )
    mode = {"single": pycolmap.CameraMode.SINGLE, "per_image": pycolmap.CameraMode.PER_IMAGE, "auto": auto}[camera_mode]
    if camera_mode == "auto" and not cameras.known:
        groups = camera_groups(image_root, names)
        mode = pycolmap.CameraMode.SINGLE  # one camera per call, one call per group
    elif mode == pycolmap.CameraMode.SINGLE:
        groups = [list(names)]
    else:
        groups = [[n] for n in names]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size)
    extraction.num_threads = -1
    extraction.sift.max_num_features = MAX_NUM_FEATURES
    if not database.exists():
        pycolmap.Database.open(str(database)).close()
    for batch in groups if mode == pycolmap.CameraMode.SINGLE else [list(names)]:
        # images enter the database first, one reader in name order: their ids no longer depend on
        # which extraction thread finished first (the mapper's choices follow the ids)
        pycolmap.import_images(
            str(database), str(image_root), camera_mode=mode, image_names=list(batch), options=reader
        )
        pycolmap.extract_features(
            str(database),
            str(image_root),
            image_names=list(batch),
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
    if cameras.known and not cameras.shared:
        set_database_cameras(database, frame_of_name)
    return groups


def set_database_cameras(database: Path, frame_of_name: Mapping[str, Frame]) -> None:
    """Give each image's camera in the database its frame's known PINHOLE intrinsics."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        for image in db.read_all_images():
            k = frame_of_name[image.name].intrinsics
            assert k is not None  # called only when every frame has intrinsics
            cam = db.read_camera(image.camera_id)
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.width, cam.height = k.width, k.height
            cam.params = [k.fx, k.fy, k.cx, k.cy]
            cam.has_prior_focal_length = True
            db.update_camera(cam)
    finally:
        db.close()
