"""Helpers the readers share: natural sort order, image listing, intrinsics files, image sizes."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.viewpoints import Intrinsics

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_EXTENSIONS = (".png", ".pgm", ".tif", ".tiff", ".npy")


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10`` (capture order for numbered files)."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder`` in natural order (hidden files skipped)."""
    if not folder.is_dir():
        return []
    files = [
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


def read_intrinsics_file(path: str | Path, width: int | None = None, height: int | None = None) -> Intrinsics:
    """Pinhole intrinsics from a file given with ``--intrinsics``.

    Accepted: a JSON object with ``fx, fy, cx, cy`` (and optionally ``width, height``); or a text
    file with a 3x3 K matrix (7-Scenes ``camera-intrinsics.txt``), or one line
    ``fx fy cx cy [width height]``. ``width``/``height`` default to the image size given.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: intrinsics file not found; pass an existing file with --intrinsics")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".json" or text.lstrip().startswith("{"):
            d = json.loads(text)
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
            width, height = int(d.get("width", width or 0)), int(d.get("height", height or 0))
        else:
            vals = np.array(text.split(), dtype=np.float64)
            if vals.size == 9:
                K = vals.reshape(3, 3)
                fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            elif vals.size in (4, 6):
                fx, fy, cx, cy = vals[:4]
                if vals.size == 6:
                    width, height = int(vals[4]), int(vals[5])
            else:
                raise ValueError(f"{vals.size} numbers")
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        raise InputError(
            f"{p}: cannot read intrinsics ({e}); write a 3x3 K matrix, 'fx fy cx cy [w h]' or JSON {{fx, fy, cx, cy}}"
        ) from None
    if not width or not height:
        raise InputError(f"{p}: intrinsics without image size; add width and height to the file")
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise InputError(f"{p}: intrinsics must be finite with positive focal lengths")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image from its header (no decoding)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise InputError(f"{path}: image not found; check the image list of the input") from None
    except Exception as e:
        raise InputError(f"{path}: unreadable image ({type(e).__name__}); replace or remove the file") from None


def opengl_to_opencv(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world with OpenGL camera axes (x right, y up, z back) -> OpenCV axes."""
    return np.asarray(T_world_cam_gl, dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])


def inside_folder(root: Path, name: str, what: str, fix: str) -> Path:
    """``root / name`` when the relative path ``name`` stays inside ``root`` (lexically: no
    absolute path, no ``..`` escape; symlinks inside the folder are the user's choice), else one
    InputError line: ``what`` names the entry, ``fix`` says what to do."""
    import os

    text = str(name)
    if not text or os.path.isabs(text) or "\0" in text:
        raise InputError(f"{what}: {text[:200]!r} is not a relative path inside {root}; {fix}")
    joined = os.path.normpath(os.path.join(root, text))
    if joined != str(root) and not joined.startswith(str(root).rstrip(os.sep) + os.sep):
        raise InputError(f"{what}: {text[:200]!r} points outside {root}; {fix}")
    return Path(joined)


def parse_up(text: str | None, where: str = "--up") -> list[float] | None:
    """``"x,y,z"`` (or ``+z``, ``-y`` ...) -> a unit vector; one line naming ``where`` otherwise."""
    if text is None or str(text).strip() == "":
        return None
    t = str(text).strip().lower()
    axes = {"x": 0, "y": 1, "z": 2}
    if len(t) in (1, 2) and t[-1] in axes and (len(t) == 1 or t[0] in "+-"):
        v = [0.0, 0.0, 0.0]
        v[axes[t[-1]]] = -1.0 if t[0] == "-" else 1.0
        return v
    try:
        vals = np.array([float(x) for x in t.replace(" ", ",").split(",") if x], dtype=np.float64)
    except ValueError:
        vals = np.zeros(0)
    if vals.shape != (3,) or not np.all(np.isfinite(vals)) or np.linalg.norm(vals) < 1e-9:
        raise InputError(f"{where} {str(text)[:80]!r}: give the world's up direction as x,y,z (e.g. 0,0,1) or +z/-y")
    return [float(v) for v in vals / np.linalg.norm(vals)]


def pose_from_quaternion(t: np.ndarray | list[float], q_xyzw: np.ndarray | list[float]) -> np.ndarray:
    """A 4x4 transform from a translation and a unit quaternion in (qx, qy, qz, qw) order (TUM,
    slambook2, Stray Scanner). The quaternion is normalised; a zero or non-finite one gives NaNs,
    which ingest refuses with the pose file named."""
    x, y, z, w = (float(v) for v in q_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    T = np.full((4, 4), np.nan)
    if n > 0 and math.isfinite(n):
        x, y, z, w = x / n, y / n, z / n, w / n
        T[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def parse_matrix(text: str, shape: tuple[int, int]) -> np.ndarray | None:
    """``shape`` numbers separated by spaces or commas, as a matrix (row-major); None otherwise."""
    try:
        vals = np.array(text.replace(",", " ").split(), dtype=np.float64)
    except ValueError:
        return None
    return vals.reshape(shape) if vals.size == shape[0] * shape[1] else None


def read_matrix_file(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """A whitespace- or comma-separated matrix of ``shape`` from a text file; one line naming the
    file otherwise."""
    try:
        vals = np.array(path.read_text().replace(",", " ").split(), dtype=np.float64)
    except FileNotFoundError:
        raise InputError(f"{path}: not found; the {what} needs it") from None
    except ValueError as e:
        raise InputError(f"{path}: not a matrix of numbers ({e}); fix the {what}") from None
    if vals.size != shape[0] * shape[1]:
        raise InputError(f"{path}: holds {vals.size} numbers, expected a {shape[0]}x{shape[1]} {what}")
    return vals.reshape(shape)


def input_description(layout: str, poses: str, intrinsics: str, depth: str, **more: str) -> dict[str, str]:
    """What a reader found and where each part came from; ingest adds ``detected`` and logs it as
    one line (``describe_input``), the manifest keeps it as ``scene.input``."""
    return {"layout": layout, "poses": poses, "intrinsics": intrinsics, "depth": depth, **more}


def describe_input(info: dict) -> str:
    """``input: NYU/slambook2 layout, detected (poses pose.txt, depth depth/ mm, intrinsics
    --intrinsics-file)``: the build log's line about the input."""
    how = "detected" if info.get("detected", True) else f"--input-format {info.get('reader', '?')}"
    parts = ", ".join(f"{k} {info[k]}" for k in ("images", "poses", "depth", "intrinsics") if info.get(k))
    extra = "".join(f"; {info[k]}" for k in ("note",) if info.get(k))
    return f"input: {info.get('layout', '?')} layout, {how} ({parts}){extra}"


def layout_intrinsics(intrinsics_file: str | Path | None, first_image: Path, layout: str, where: Path) -> Intrinsics:
    """The ``--intrinsics-file`` of a layout that carries no intrinsics of its own, read for the
    size of its first image; without one, one line naming the flag (never guessed: docs/inputs.md)."""
    if intrinsics_file is None:
        raise InputError(
            f"{where}: the {layout} layout holds no camera intrinsics; pass --intrinsics-file FILE "
            "('fx fy cx cy' or a 3x3 K; docs/inputs.md lists the published values)"
        )
    return read_intrinsics_file(intrinsics_file, *image_size(first_image))
