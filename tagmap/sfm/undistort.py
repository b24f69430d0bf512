"""SfM step 5: PINHOLE intrinsics for every registered frame, undistorting when needed."""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from pathlib import Path

from tagmap.frames import Frame
from tagmap.readers.colmap_model import PINHOLE_MODELS, pinhole_intrinsics, read_reconstruction
from tagmap.viewpoints import Intrinsics


def pinhole_frames(
    rec, image_to_frame: Mapping[int, Frame], work: Path, image_root: Path
) -> tuple[dict[str, Intrinsics], dict[str, str], set[str], Path | None]:
    """``(intrinsics, image paths, camera models, undistorted folder)`` per frame id.

    When an estimated camera has distortion, the images and model are undistorted into
    ``work/undistorted`` (``pycolmap.undistort_images``) and the frames point at the copies.
    """
    import pycolmap

    image_paths = {f.frame_id: f.image_path for f in image_to_frame.values()}
    camera_models = {rec.cameras[rec.images[iid].camera_id].model_name for iid in image_to_frame}
    intrinsics_rec = rec
    undistorted = None
    if camera_models - set(PINHOLE_MODELS):
        undistorted = work / "undistorted"
        shutil.rmtree(undistorted, ignore_errors=True)
        pycolmap.undistort_images(str(undistorted), str(work / "sparse"), str(image_root), output_type="COLMAP")
        intrinsics_rec = read_reconstruction(undistorted / "sparse")
        image_paths = {
            f.frame_id: str(undistorted / "images" / Path(f.image_path).relative_to(image_root))
            for f in image_to_frame.values()
        }
    intrinsics = {}
    by_name = {im.name: im for im in intrinsics_rec.images.values()}
    for iid, frame in image_to_frame.items():
        cam = intrinsics_rec.cameras[by_name[rec.images[iid].name].camera_id]
        intrinsics[frame.frame_id] = pinhole_intrinsics(cam)
    return intrinsics, image_paths, camera_models, undistorted
