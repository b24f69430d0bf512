"""Read and write the label-carrying scene folder (docs/scene-format.md).

A scene folder holds ``cameras.json`` (poses camera-to-world, OpenCV axes, metres; pinhole
intrinsics in COLMAP's pixel convention), ``instances.json`` (ground-truth instances and rooms),
``images/``, ``depth/`` (uint16 mm), ``labels/`` (uint16 instance ids) and optionally
``mesh.ply`` and ``scene.json``. The procedural generator and ``tagmap simulate-views`` write
it; the pipeline, the labels tagger and the evaluation read it through ``read_scene_folder``.

Every problem found while reading raises :class:`tagmap.errors.InputError` with one line that
names the file and says how to fix it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError
from tagmap.mapdir.atomic import replace_dir, write_text_atomic
from tagmap.names import normalise_whitespace, tag_name
from tagmap.viewpoints import Intrinsics, check_rigid

CAMERAS_FILE = "cameras.json"
INSTANCES_FILE = "instances.json"
MESH_FILE = "mesh.ply"
SCENE_PARAMS_FILE = "scene.json"
CAMERAS_FORMAT = "tagmap-scene"
INSTANCES_FORMAT = "tagmap-scene-instances"
FORMAT_VERSION = 1
INSTANCE_KINDS = ("object", "region")
MAX_INSTANCE_ID = 65535
PNG_COMPRESS_LEVEL = 3  # fast zlib level: renders are written many at a time


@dataclass
class SceneFrame:
    """One frame: absolute file paths (depth/labels may be None), pose and intrinsics."""

    frame_id: str
    image_path: Path
    depth_path: Path | None
    labels_path: Path | None
    T_world_cam: np.ndarray
    intrinsics: Intrinsics

    @property
    def camera_center(self) -> np.ndarray:
        return self.T_world_cam[:3, 3].copy()


@dataclass(frozen=True)
class SceneInstance:
    """A ground-truth instance; ``id`` is its value in the labels images."""

    id: int
    class_name: str
    kind: str  # "object" | "region"
    room: str | None
    box: tuple[float, float, float, float, float, float]

    def to_json(self) -> dict:
        return {
            "id": int(self.id),
            "class": self.class_name,
            "kind": self.kind,
            "room": self.room,
            "box": [float(v) for v in self.box],
        }


@dataclass(frozen=True)
class SceneRoom:
    """A room: unique ``name`` (``bedroom 2``), its tag ``class_name`` (``bedroom``) and box."""

    name: str
    class_name: str
    box: tuple[float, float, float, float, float, float]

    def to_json(self) -> dict:
        return {"name": self.name, "class": self.class_name, "box": [float(v) for v in self.box]}


@dataclass
class SceneFolder:
    """A parsed scene folder (see docs/scene-format.md)."""

    root: Path
    frames: list[SceneFrame]
    instances: list[SceneInstance]
    rooms: list[SceneRoom]
    depth_scale: float
    world_up: np.ndarray | None
    mesh_path: Path | None
    params: dict | None = None
    instance_by_id: dict[int, SceneInstance] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.instance_by_id = {inst.id: inst for inst in self.instances}

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses in frame order."""
        return np.stack([f.T_world_cam for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    def room_by_name(self, name: str) -> SceneRoom:
        for room in self.rooms:
            if room.name == name:
                return room
        raise KeyError(f"no room {name!r} in {self.root}")


# --- writing ----------------------------------------------------------------------------------


def frame_record(
    frame_id: str,
    T_world_cam: np.ndarray,
    intrinsics: Intrinsics,
    image: str | None = None,
    depth: str | None = "default",
    labels: str | None = "default",
) -> dict:
    """The ``cameras.json`` record of one frame, with the default relative file names."""
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(4, 4)
    return {
        "frame_id": frame_id,
        "image": image if image is not None else f"images/{frame_id}.png",
        "depth": f"depth/{frame_id}.png" if depth == "default" else depth,
        "labels": f"labels/{frame_id}.png" if labels == "default" else labels,
        "T_world_cam": [float(v) for v in T.reshape(16)],
        "fx": float(intrinsics.fx),
        "fy": float(intrinsics.fy),
        "cx": float(intrinsics.cx),
        "cy": float(intrinsics.cy),
        "width": int(intrinsics.width),
        "height": int(intrinsics.height),
    }


def write_cameras_json(
    scene_dir: str | os.PathLike,
    frames: Sequence[Mapping[str, Any]],
    depth_scale: float = 1000.0,
    world_up: Sequence[float] | None = (0.0, 0.0, 1.0),
) -> Path:
    """Write ``cameras.json`` atomically. ``frames``: records as made by :func:`frame_record`."""
    doc = {
        "format": CAMERAS_FORMAT,
        "version": FORMAT_VERSION,
        "depth_scale": float(depth_scale),
        "world_up": None if world_up is None else [float(v) for v in world_up],
        "frames": [dict(f) for f in frames],
    }
    path = Path(scene_dir) / CAMERAS_FILE
    write_text_atomic(path, json.dumps(doc, indent=1) + "\n")
    return path


def write_instances_json(
    scene_dir: str | os.PathLike, instances: Iterable[SceneInstance], rooms: Iterable[SceneRoom] = ()
) -> Path:
    """Write ``instances.json`` atomically (instances sorted by id)."""
    doc = {
        "format": INSTANCES_FORMAT,
        "version": FORMAT_VERSION,
        "instances": [inst.to_json() for inst in sorted(instances, key=lambda i: i.id)],
        "rooms": [room.to_json() for room in rooms],
    }
    path = Path(scene_dir) / INSTANCES_FILE
    write_text_atomic(path, json.dumps(doc, indent=1) + "\n")
    return path


# --- reading ----------------------------------------------------------------------------------


def _load_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise InputError(f"{path}: missing; a scene folder needs {what} (see docs/scene-format.md)")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc}); rewrite it (see docs/scene-format.md)") from None


def _check_header(path: Path, doc: Any, expected_format: str) -> None:
    if not isinstance(doc, dict):
        raise InputError(f'{path}: expected a JSON object with "format": "{expected_format}"')
    if doc.get("format") != expected_format:
        raise InputError(
            f'{path}: "format" is {doc.get("format")!r}, expected {expected_format!r}; '
            "write it as described in docs/scene-format.md"
        )
    version = doc.get("version")
    if not isinstance(version, int) or version < 1:
        raise InputError(f'{path}: "version" must be a positive integer (got {version!r})')
    if version > FORMAT_VERSION:
        raise InputError(
            f"{path}: version {version} is newer than this tagmap reads ({FORMAT_VERSION}); upgrade tagmap"
        )


def _number(path: Path, where: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{path}: {where} must be a finite number (got {value!r})")
    if positive and value <= 0:
        raise InputError(f"{path}: {where} must be > 0 (got {value!r})")
    return float(value)


Box = tuple[float, float, float, float, float, float]  # (xmin, ymin, zmin, xmax, ymax, zmax), metres


def as_box(values: Any) -> Box:
    """Six numbers ``(xmin, ymin, zmin, xmax, ymax, zmax)`` as a ``Box`` of floats."""
    b = tuple(float(v) for v in values)
    if len(b) != 6:
        raise ValueError(f"a box has 6 numbers, got {len(b)}")
    return b  # six numbers: checked above


def _box(path: Path, where: str, value: Any) -> Box:
    if not isinstance(value, (list, tuple)) or len(value) != 6:
        raise InputError(f'{path}: {where} "box" must be [xmin, ymin, zmin, xmax, ymax, zmax]')
    box = tuple(_number(path, f"{where} box", v) for v in value)
    if any(box[i] > box[i + 3] for i in range(3)):
        raise InputError(f"{path}: {where} box {list(box)} has a min above its max; swap them")
    return box  # type: ignore[return-value]


def _relative_file(root: Path, cameras_path: Path, where: str, value: Any, check: bool, optional: bool) -> Path | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value:
        raise InputError(f"{cameras_path}: {where} must be a path relative to the scene folder (got {value!r})")
    full = root / value
    if check and not full.is_file():
        raise InputError(f"{full}: missing (named by {where} in {cameras_path}); add the file or fix the entry")
    return full


def _required(path: Path | None) -> Path:
    assert path is not None  # _relative_file(optional=False) raises instead of returning None
    return path


def read_cameras_json(root: Path, check_files: bool = True) -> tuple[list[SceneFrame], float, np.ndarray | None]:
    """Frames, depth scale and world up of ``root/cameras.json`` (validated)."""
    path = root / CAMERAS_FILE
    doc = _load_json(path, "cameras.json with the frames' poses and intrinsics")
    _check_header(path, doc, CAMERAS_FORMAT)
    depth_scale = _number(path, '"depth_scale"', doc.get("depth_scale", 1000.0), positive=True)
    up_raw = doc.get("world_up")
    world_up = None
    if up_raw is not None:
        if not isinstance(up_raw, list) or len(up_raw) != 3:
            raise InputError(f'{path}: "world_up" must be [x, y, z] or null (got {up_raw!r})')
        world_up = np.array([_number(path, '"world_up"', v) for v in up_raw])
        norm = np.linalg.norm(world_up)
        if norm < 1e-9:
            raise InputError(f'{path}: "world_up" is the zero vector; give a unit vector or null')
        world_up = world_up / norm
    raw_frames = doc.get("frames")
    if not isinstance(raw_frames, list) or not raw_frames:
        raise InputError(f'{path}: "frames" must be a non-empty list of frames (see docs/scene-format.md)')
    frames: list[SceneFrame] = []
    seen: set[str] = set()
    for index, rec in enumerate(raw_frames):
        where = f"frames[{index}]"
        if not isinstance(rec, dict):
            raise InputError(f"{path}: {where} must be an object")
        frame_id = rec.get("frame_id")
        if not isinstance(frame_id, str) or not frame_id:
            raise InputError(f'{path}: {where} needs a string "frame_id"')
        where = f"frame {frame_id!r}"
        if frame_id in seen:
            raise InputError(f"{path}: duplicate frame_id {frame_id!r}; frame ids must be unique")
        seen.add(frame_id)
        pose = rec.get("T_world_cam")
        if not isinstance(pose, list) or len(pose) != 16:
            raise InputError(f'{path}: {where} "T_world_cam" must be 16 numbers (row-major 4x4 camera-to-world)')
        T = np.array([_number(path, f"{where} T_world_cam", v) for v in pose]).reshape(4, 4)
        reason = check_rigid(T)
        if reason is not None:
            raise InputError(f"{path}: {where}: {reason}; give a rigid camera-to-world pose")
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in rec]
        if missing:
            raise InputError(f"{path}: {where} lacks {', '.join(missing)}; add the pinhole intrinsics")
        width, height = rec["width"], rec["height"]
        if not isinstance(width, int) or not isinstance(height, int) or width <= 0 or height <= 0:
            raise InputError(f"{path}: {where} width/height must be positive integers (got {width!r}, {height!r})")
        intrinsics = Intrinsics(
            _number(path, f"{where} fx", rec["fx"], positive=True),
            _number(path, f"{where} fy", rec["fy"], positive=True),
            _number(path, f"{where} cx", rec["cx"]),
            _number(path, f"{where} cy", rec["cy"]),
            width,
            height,
        )
        frames.append(
            SceneFrame(
                frame_id=frame_id,
                image_path=_required(
                    _relative_file(root, path, f'{where} "image"', rec.get("image"), check_files, optional=False)
                ),
                depth_path=_relative_file(root, path, f'{where} "depth"', rec.get("depth"), check_files, optional=True),
                labels_path=_relative_file(
                    root, path, f'{where} "labels"', rec.get("labels"), check_files, optional=True
                ),
                T_world_cam=T,
                intrinsics=intrinsics,
            )
        )
    return frames, depth_scale, world_up


def read_instances_json(path: Path) -> tuple[list[SceneInstance], list[SceneRoom]]:
    """Instances and rooms of an ``instances.json`` (validated)."""
    doc = _load_json(path, "instances.json with the ground-truth instances")
    _check_header(path, doc, INSTANCES_FORMAT)
    raw_rooms = doc.get("rooms", [])
    if not isinstance(raw_rooms, list):
        raise InputError(f'{path}: "rooms" must be a list')
    rooms: list[SceneRoom] = []
    for index, rec in enumerate(raw_rooms):
        if not isinstance(rec, dict) or not isinstance(rec.get("name"), str) or not rec["name"]:
            raise InputError(f'{path}: rooms[{index}] needs a string "name"')
        name = normalise_whitespace(rec["name"])  # as classes are: a region's class may name its room
        if any(r.name == name for r in rooms):
            raise InputError(f"{path}: duplicate room name {name!r}; room names must be unique (e.g. 'bedroom 2')")
        class_name = rec.get("class", name)
        if not isinstance(class_name, str) or not class_name:
            raise InputError(f'{path}: room {name!r} "class" must be a non-empty string')
        class_name = tag_name(class_name, f'{path}: room {name!r} "class"', "fix the class in instances.json")
        rooms.append(SceneRoom(name, class_name, _box(path, f"room {name!r}", rec.get("box"))))
    room_names = {r.name for r in rooms}
    raw_instances = doc.get("instances")
    if not isinstance(raw_instances, list):
        raise InputError(f'{path}: "instances" must be a list of instances (see docs/scene-format.md)')
    instances: list[SceneInstance] = []
    seen: set[int] = set()
    for index, rec in enumerate(raw_instances):
        if not isinstance(rec, dict):
            raise InputError(f"{path}: instances[{index}] must be an object")
        inst_id = rec.get("id")
        if isinstance(inst_id, bool) or not isinstance(inst_id, int) or not 1 <= inst_id <= MAX_INSTANCE_ID:
            raise InputError(
                f'{path}: instances[{index}] "id" must be an integer in 1..{MAX_INSTANCE_ID} (got {inst_id!r})'
            )
        if inst_id in seen:
            raise InputError(f"{path}: duplicate instance id {inst_id}; ids must be unique")
        seen.add(inst_id)
        where = f"instance {inst_id}"
        class_name = rec.get("class")
        if not isinstance(class_name, str) or not class_name:
            raise InputError(f'{path}: {where} needs a non-empty string "class"')
        class_name = tag_name(class_name, f'{path}: {where} "class"', "fix the class in instances.json")
        kind = rec.get("kind")
        if kind not in INSTANCE_KINDS:
            raise InputError(f'{path}: {where} "kind" is {kind!r}; use "object" or "region"')
        room = rec.get("room")
        if room is not None and not isinstance(room, str):
            raise InputError(f'{path}: {where} "room" must be a room name or null')
        room = None if room is None else normalise_whitespace(room)
        if room is not None and rooms and room not in room_names:
            raise InputError(
                f'{path}: {where} names room {room!r}, which is not in "rooms"; add the room or fix the name'
            )
        instances.append(SceneInstance(inst_id, class_name, kind, room, _box(path, where, rec.get("box"))))
    return instances, rooms


def read_scene_folder(
    path: str | os.PathLike, check_files: bool = True, require_instances: bool = False
) -> SceneFolder:
    """Parse and validate a scene folder.

    ``check_files``: every image/depth/labels file named in ``cameras.json`` must exist.
    ``require_instances``: ``instances.json`` must exist (labels tagger, evaluation); otherwise a
    folder without it reads with no instances and no rooms.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder; give a scene folder with cameras.json (see docs/scene-format.md)")
    frames, depth_scale, world_up = read_cameras_json(root, check_files=check_files)
    instances_path = root / INSTANCES_FILE
    if instances_path.exists() or require_instances:
        instances, rooms = read_instances_json(instances_path)
    else:
        instances, rooms = [], []
    params = None
    params_path = root / SCENE_PARAMS_FILE
    if params_path.is_file():
        params = _load_json(params_path, "scene.json")
    mesh_path = root / MESH_FILE
    return SceneFolder(
        root=root,
        frames=frames,
        instances=instances,
        rooms=rooms,
        depth_scale=depth_scale,
        world_up=world_up,
        mesh_path=mesh_path if mesh_path.is_file() else None,
        params=params,
    )


def load_depth_m(frame: SceneFrame, depth_scale: float) -> np.ndarray | None:
    """The frame's depth in metres (float32, 0 = invalid), or None when it has no depth file."""
    if frame.depth_path is None:
        return None
    raw = _load_png(frame.depth_path, np.uint16, frame.intrinsics)
    return raw.astype(np.float32) / np.float32(depth_scale)


def load_labels(frame: SceneFrame) -> np.ndarray | None:
    """The frame's instance-id image (uint16, 0 = none), or None when it has no labels file."""
    if frame.labels_path is None:
        return None
    return _load_png(frame.labels_path, np.uint16, frame.intrinsics)


def load_image(frame: SceneFrame) -> np.ndarray:
    """The frame's RGB image, uint8 (H, W, 3)."""
    from PIL import Image

    try:
        with Image.open(frame.image_path) as img:
            rgb = np.asarray(img.convert("RGB"))
    except OSError as exc:
        raise InputError(f"{frame.image_path}: unreadable image ({exc}); re-export it as PNG or JPEG") from None
    return rgb


def _load_png(path: Path, dtype: type, intrinsics: Intrinsics) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as img:
            arr = np.asarray(img)
    except OSError as exc:
        raise InputError(f"{path}: unreadable PNG ({exc}); rewrite it as a 16-bit PNG") from None
    if arr.ndim != 2:
        raise InputError(f"{path}: expected a single-channel 16-bit PNG, got shape {arr.shape}")
    if arr.shape != (intrinsics.height, intrinsics.width):
        raise InputError(
            f"{path}: size {arr.shape[1]}x{arr.shape[0]} differs from the frame's "
            f"{intrinsics.width}x{intrinsics.height} in cameras.json; resize it or fix the intrinsics"
        )
    return arr.astype(dtype, copy=False)


def write_uint16_png(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a uint16 (H, W) array as a 16-bit grayscale PNG (no atomic rename: callers render
    into a temporary folder)."""
    from PIL import Image

    arr = np.ascontiguousarray(array, dtype=np.uint16)
    Image.fromarray(arr).save(path, format="PNG", compress_level=PNG_COMPRESS_LEVEL)


def write_rgb_png(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an RGB uint8 (H, W, 3) image as PNG."""
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(array, dtype=np.uint8)).save(
        path, format="PNG", compress_level=PNG_COMPRESS_LEVEL
    )


@contextmanager
def rendering_into(out_dir: Path, normal_permissions: bool = False) -> Iterator[Path]:
    """A temporary folder beside ``out_dir``, with ``images/``, ``depth/`` and ``labels/``, for a
    generator to render a scene folder into: it replaces ``out_dir`` when the block ends and is
    removed when the block raises. ``mkdtemp`` makes it 0700; ``normal_permissions`` gives it the
    umask's permissions instead."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        if normal_permissions:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o777 & ~umask)
        for sub in ("images", "depth", "labels"):
            (tmp / sub).mkdir()
        yield tmp
        replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_rendered_view(folder: Path, frame_id: str, rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray) -> None:
    """One rendered view into the scene folder a generator is writing: ``images/ID.png`` (RGB),
    ``depth/ID.png`` (uint16 millimetres, clipped at 65.535 m) and ``labels/ID.png`` (instance ids)."""
    write_rgb_png(folder / "images" / f"{frame_id}.png", rgb)
    write_uint16_png(
        folder / "depth" / f"{frame_id}.png", np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
    )
    write_uint16_png(folder / "labels" / f"{frame_id}.png", labels)


# --- folders the generators made ------------------------------------------------------------------
GENERATED_MARKER = "tagmap-generated.json"  # written by generate-scene / simulate-views into their output


def check_replaceable_output(out_dir: str | os.PathLike, command: str) -> None:
    """``out_dir`` may be (re)written by a generator: it does not exist, is empty, or holds the
    marker a generator wrote (``GENERATED_MARKER``); any other folder (a 3D Gaussian Splatting
    output has a ``cameras.json`` too) is refused with one line, never replaced."""
    from tagmap.errors import InputError

    out = Path(out_dir)
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; pick another output folder for {command}")
    if not any(out.iterdir()) or (out / GENERATED_MARKER).is_file():
        return
    raise InputError(
        f"{out}: folder is not empty and was not made by tagmap {command} (no {GENERATED_MARKER}); "
        "pick an empty or new output folder"
    )


def write_generated_marker(folder: str | os.PathLike, command: str, **info: Any) -> None:
    """Mark a generator's output folder as replaceable by the next run of ``command``."""
    doc = {"generator": f"tagmap {command}", **info}
    (Path(folder) / GENERATED_MARKER).write_text(json.dumps(doc, indent=1, default=str) + "\n")
