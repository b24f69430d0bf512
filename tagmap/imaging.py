"""Image loading with clear errors: RGB photos, depth maps and per-pixel label images.

Depth in metres is ``tagmap.depth.load_depth_m`` (on top of :func:`read_depth_raw`, the one decoder).

Every loader decodes the whole file (``Image.load()``), so a truncated or corrupt file fails here,
with an :class:`~tagmap.errors.InputError` naming the file, instead of later inside a model or a
voxel grid. Pixels are returned as they are stored: no EXIF rotation is applied, because SfM and
the intrinsics of every supported dataset refer to the stored pixel grid.

Conventions (docs/conventions.md): depth is metres along the camera z axis, 0 or NaN = invalid;
label images hold instance ids, 0 = none.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageFile, UnidentifiedImageError

from tagmap.errors import InputError

PathLike = str | os.PathLike

# 16-bit and 32-bit integer modes Pillow uses for single-channel PNG / PGM / TIFF files.
_INTEGER_MODES = {"I;16", "I;16B", "I;16L", "I;16N", "I", "L", "1", "P"}
_FLOAT_MODES = {"F"}


def _open_decoded(path: PathLike, what: str) -> Image.Image:
    """Open ``path`` and decode every pixel; raise InputError naming the file on any failure."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {what} not found (check the path)")
    if ImageFile.LOAD_TRUNCATED_IMAGES:
        # Someone switched Pillow to pad truncated files with grey; we want to know instead.
        ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        img = Image.open(p)
        img.load()
    except UnidentifiedImageError:
        raise InputError(f"{p}: not a readable image file (unknown or corrupt format); re-export the {what}") from None
    except (OSError, SyntaxError, ValueError) as exc:
        # Pillow raises OSError("image file is truncated ...") for cut-off JPEG/PNG data.
        raise InputError(f"{p}: {what} is truncated or corrupt ({exc}); re-copy or re-export the file") from None
    return img


def load_rgb(path: PathLike) -> np.ndarray:
    """Load an image file as RGB uint8 ``(H, W, 3)``.

    Grey, palette, RGBA and 16-bit files are converted to 8-bit RGB (alpha is dropped).
    """
    img = _open_decoded(path, "image")
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        # 16-bit grey: scale to 8 bits instead of clipping (Pillow's convert would clip at 255).
        grey = np.asarray(img).astype(np.float64)
        top = 65535.0 if img.mode.startswith("I;16") else max(float(grey.max()), 1.0)
        grey8 = np.clip(np.rint(grey / top * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(grey8[:, :, None], 3, axis=2)
    if img.mode != "RGB":
        img = img.convert("RGB")
    rgb = np.asarray(img, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise InputError(f"{path}: image has shape {rgb.shape}, expected (H, W, 3)")
    return np.ascontiguousarray(rgb)


def read_depth_raw(path: PathLike) -> tuple[np.ndarray, bool]:
    """Decode a depth map without converting units: ``(values (H, W), is_float)``.

    The one depth decoder of the project: 16-bit / 32-bit integer images (PNG, PGM, TIFF), float
    images (mode ``F``) and ``.npy`` arrays; anything unreadable, truncated or multi-channel raises
    InputError naming the file.
    """
    p = Path(path)
    if p.suffix.lower() == ".npy":
        if not p.is_file():
            raise InputError(f"{p}: depth map not found (check the path)")
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{p}: unreadable .npy depth map ({exc}); re-export it") from None
        is_float = bool(np.issubdtype(arr.dtype, np.floating))
    else:
        img = _open_decoded(p, "depth map")
        if img.mode in _FLOAT_MODES:
            arr, is_float = np.asarray(img, dtype=np.float32), True
        elif img.mode in _INTEGER_MODES and len(img.getbands()) == 1:
            arr, is_float = np.asarray(img), False
            if arr.size and int(arr.min()) < 0:
                raise InputError(f"{p}: depth map has negative integer values; expected unsigned 16-bit depth")
        else:
            raise InputError(
                f"{p}: depth map has {img.mode} pixels ({len(img.getbands())} channels); "
                "expected a single-channel 16-bit PNG in millimetres or a float TIFF in metres"
            )
    if arr.ndim != 2:
        raise InputError(f"{p}: depth map has shape {arr.shape}, expected (H, W)")
    return arr, is_float


def load_labels(path: PathLike) -> np.ndarray:
    """Load a per-pixel instance-id image as uint16 ``(H, W)``; 0 = no instance.

    Accepts single-channel 8- or 16-bit PNG (the scene folder format writes 16-bit).
    """
    img = _open_decoded(path, "label image")
    if len(img.getbands()) != 1 or img.mode not in _INTEGER_MODES:
        raise InputError(
            f"{path}: label image has {img.mode} pixels ({len(img.getbands())} channels); "
            "expected a single-channel 16-bit PNG of instance ids"
        )
    raw = np.asarray(img)  # palette ("P") images give their indices, which are the ids
    if raw.size and (int(raw.min()) < 0 or int(raw.max()) > 65535):
        raise InputError(f"{path}: label ids outside 0..65535; expected uint16 instance ids")
    return raw.astype(np.uint16)
