"""SfM step 1: SIFT features into the COLMAP database; known intrinsics become PINHOLE priors."""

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


def extract_features(
    database: Path,
    image_root: Path,
    names: Sequence[str],
    frame_of_name: Mapping[str, Frame],
    cameras: Cameras,
    camera_mode: str,
    max_image_size: int,
) -> None:
    """SIFT on images downscaled to ``max_image_size`` (keypoints in full-size pixels)."""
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
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size)
    extraction.num_threads = -1
    extraction.sift.max_num_features = MAX_NUM_FEATURES
    pycolmap.extract_features(
        str(database),
        str(image_root),
        image_names=list(names),
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    if cameras.known and not cameras.shared:
        set_database_cameras(database, frame_of_name)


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
