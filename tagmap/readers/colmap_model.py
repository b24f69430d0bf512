"""COLMAP sparse models (binary or text, COLMAP 3 three-file or COLMAP 4 with rigs/frames).

The model is looked for in ``sparse/0``, ``sparse`` or the scene folder itself; images in
``images/`` beside ``sparse`` (or ``images_dir``). COLMAP stores world-to-camera
(``cam_from_world``) with OpenCV axes: poses are inverted here. Only registered images become
frames. Cameras that are not pinhole (SIMPLE_RADIAL, RADIAL, OPENCV, ...) are undistorted to
PINHOLE with pycolmap's undistorter into ``undistort_dir`` (the pipeline gives its ingest stage
folder, whose hash covers the model's and images' content, so an edited model is undistorted
anew; without one, a fresh private temporary folder: nothing is ever reused from a shared
place); frames then point at the undistorted images. Image names must stay inside the images
folder (``../x.jpg`` is refused).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import input_description, natural_key
from tagmap.viewpoints import Intrinsics

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def _is_model_dir(d: Path) -> bool:
    return (
        d.is_dir()
        and any((d / f"cameras.{ext}").is_file() for ext in ("bin", "txt"))
        and any((d / f"images.{ext}").is_file() for ext in ("bin", "txt"))
    )


def find_model_dir(scene_dir: Path) -> Path | None:
    """``sparse/0``, ``sparse``, hloc's ``outputs/sfm`` (or ``sfm``) or the folder itself, whichever
    holds cameras + images files first."""
    for d in (
        scene_dir / "sparse" / "0",
        scene_dir / "sparse",
        scene_dir / "outputs" / "sfm",
        scene_dir / "sfm",
        scene_dir,
    ):
        if _is_model_dir(d):
            return d
    return None


def pinhole_intrinsics(camera) -> Intrinsics:
    """Pinhole intrinsics of a pycolmap SIMPLE_PINHOLE or PINHOLE camera (COLMAP pixel convention)."""
    p = np.asarray(camera.params, dtype=np.float64)
    name = camera.model_name
    if name == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif name == "PINHOLE":
        fx, fy, cx, cy = p[:4]
    else:
        raise ValueError(f"camera model {name} is not pinhole")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(camera.width), int(camera.height))


def cam_to_world(image) -> np.ndarray:
    """Camera-to-world 4x4 of a registered pycolmap image."""
    T = np.eye(4)
    T[:3, :4] = image.cam_from_world().matrix()
    return np.linalg.inv(T)


def private_undistort_dir() -> Path:
    """A new folder only this process uses (0700, never reused): undistortion without a stage folder."""
    return Path(tempfile.mkdtemp(prefix="tagmap-undistorted-"))


def undistort_model(model_dir: Path, images_dir: Path, out_dir: Path, max_image_size: int = -1) -> Path:
    """Undistort a model and its images to PINHOLE with pycolmap; returns the undistorted model folder.

    Writes ``out_dir/images`` and ``out_dir/sparse`` (an earlier content of ``out_dir`` is
    replaced: nothing is reused, so an edited model never gives old images or poses).
    """
    import shutil

    import pycolmap

    for sub in ("images", "sparse", "stereo"):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = int(max_image_size)
    try:
        pycolmap.undistort_images(
            str(out_dir), str(model_dir), str(images_dir), output_type="COLMAP", undistort_options=opts
        )
    except Exception as exc:  # pycolmap raises plain RuntimeErrors
        raise InputError(
            f"{model_dir}: undistorting its images failed ({type(exc).__name__}: {str(exc)[:200]}); check the "
            "images folder and the cameras"
        ) from None
    if not _is_model_dir(out_dir / "sparse"):
        raise InputError(f"{model_dir}: undistortion wrote no model; check that the images folder holds its images")
    return out_dir / "sparse"


def check_image_names(names, images: Path, model_dir: Path) -> None:
    """Every image name of a model must be a relative path inside the images folder."""
    from tagmap.readers.common import inside_folder

    for name in names:
        inside_folder(
            images,
            name,
            f"{model_dir}: image name",
            "image names must be paths relative to the images folder (fix the model, or pass --images-dir)",
        )


def read_reconstruction(model_dir: Path):
    import pycolmap

    try:
        rec = pycolmap.Reconstruction()
        rec.read(str(model_dir))
    except Exception as e:
        raise InputError(
            f"{model_dir}: unreadable COLMAP model ({type(e).__name__}: {e}); re-export it from COLMAP"
        ) from None
    return rec


def read_colmap_model(
    scene_dir: str | Path,
    images_dir: str | Path | None = None,
    undistort_dir: str | Path | None = None,
) -> FrameTable:
    scene = Path(scene_dir).resolve()
    model_dir = find_model_dir(scene)
    if model_dir is None:
        raise InputError(
            f"{scene}: no COLMAP model (cameras + images files in sparse/0, sparse, outputs/sfm, sfm or the folder "
            "itself)"
        )
    if images_dir is None:
        # images/ beside sparse/ (the scene folder), or beside the model folder when it was given directly
        candidates = [scene / "images", scene.parent / "images", scene.parent.parent / "images"]
        images = next((c for c in candidates if c.is_dir() and any(c.iterdir())), None)
        if images is None:
            raise InputError(
                f"{scene}: COLMAP model found but no images/ folder beside it; pass the image folder as --images-dir"
            )
    else:
        images = Path(images_dir).resolve()
    rec = read_reconstruction(model_dir)
    registered = [im for im in rec.images.values() if im.has_pose]
    if not registered:
        raise InputError(
            f"{model_dir}: the COLMAP model has no registered images; run the mapper again or give images without a "
            "model"
        )
    check_image_names([im.name for im in registered], images, model_dir)
    non_pinhole = sorted({rec.cameras[im.camera_id].model_name for im in registered} - set(PINHOLE_MODELS))
    extra = {"colmap_model": str(model_dir), "colmap_images": str(images), "colmap_points3D": int(rec.num_points3D())}
    try:
        model_name = model_dir.relative_to(scene).as_posix() or "."
    except ValueError:
        model_name = str(model_dir)
    extra["input"] = input_description(
        "COLMAP model",
        f"{model_name} (cam_from_world)",
        f"{model_name} cameras" + (f" ({', '.join(non_pinhole)} undistorted to PINHOLE)" if non_pinhole else ""),
        "none",
    )
    if non_pinhole:
        out = Path(undistort_dir) if undistort_dir is not None else private_undistort_dir()
        model_dir = undistort_model(model_dir, images, out)
        images = out / "images"
        rec = read_reconstruction(model_dir)
        registered = [im for im in rec.images.values() if im.has_pose]
        extra.update(
            {"undistorted_from": non_pinhole, "undistorted_model": str(model_dir), "undistorted_images": str(images)}
        )
    frames = []
    for im in sorted(registered, key=lambda im: natural_key(im.name)):
        stem = im.name.rsplit(".", 1)[0]
        frames.append(
            Frame(
                frame_id=stem,
                image_path=str(images / im.name),
                T_world_cam=cam_to_world(im),
                intrinsics=pinhole_intrinsics(rec.cameras[im.camera_id]),
            )
        )
    return FrameTable(
        frames=frames,
        source_format="colmap",
        pose_convention="world_to_camera OpenCV (COLMAP cam_from_world), inverted",
        scene_dir=str(scene),
        extra=extra,
    )


READER = Reader(
    "colmap",
    read=lambda scene, req: read_colmap_model(scene, images_dir=req.images_dir, undistort_dir=req.undistort_dir),
    detect=lambda scene: find_model_dir(scene) is not None,
    order=30,
)
