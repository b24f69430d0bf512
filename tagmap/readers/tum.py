"""TUM RGB-D benchmark sequences: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``.

Layout (the TUM RGB-D benchmark's file formats page, Sturm et al. IROS 2012): ``rgb.txt`` and
``depth.txt`` list ``timestamp filename`` per line (``#`` comments), ``groundtruth.txt`` lists
``timestamp tx ty tz qx qy qz qw``: the colour camera's optical centre and orientation in the
motion-capture world, i.e. camera-to-world with OpenCV camera axes, metres. Depth PNGs are
16-bit with 5000 units per metre (0 = invalid).

The streams are not synchronised: frames are associated by timestamp as TUM's ``associate.py``
does (every pair closer than ``MAX_DIFFERENCE_S`` = 0.02 s is a candidate; candidates are taken
greedily by increasing time difference, each entry used at most once), colour to depth, then
colour to ground truth. Colour frames left without a partner are left out and counted in
``extra["unassociated"]`` (not an error: association always drops a few). Without
``groundtruth.txt`` poses come from SfM (depth gives the scale); without ``depth.txt`` the
frames have no depth. TUM folders carry no intrinsics: ``--intrinsics-file`` is required
(docs/inputs.md lists the published freiburg1/2/3 calibrations).
"""

from __future__ import annotations

from pathlib import Path

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.readers import Reader
from tagmap.readers.common import input_description, inside_folder, layout_intrinsics, pose_from_quaternion

LAYOUT = "TUM RGB-D"
MAX_DIFFERENCE_S = 0.02  # associate.py's default
DEPTH_SCALE = 5000.0  # stored units per metre


def is_tum(scene: Path) -> bool:
    return (scene / "rgb.txt").is_file() and ((scene / "depth.txt").is_file() or (scene / "groundtruth.txt").is_file())


def read_stamped(path: Path, n_values: int | None = None) -> dict[float, list[str]]:
    """``timestamp value ...`` lines (commas and tabs count as spaces, ``#`` lines skipped)."""
    out: dict[float, list[str]] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        text = line.replace(",", " ").replace("\t", " ").strip()
        if not text or text.startswith("#"):
            continue
        tok = text.split()
        try:
            stamp = float(tok[0])
        except ValueError:
            raise InputError(f"{path}: line {number} does not start with a timestamp; fix the line") from None
        if len(tok) < 2 or (n_values is not None and len(tok) - 1 != n_values):
            want = "a file name" if n_values is None else f"{n_values} values"
            raise InputError(f"{path}: line {number} needs a timestamp and {want}; fix the line")
        out[stamp] = tok[1:]
    return out


def associate(first: list[float], second: list[float], max_difference: float = MAX_DIFFERENCE_S) -> dict[float, float]:
    """first stamp -> second stamp: all pairs closer than ``max_difference``, taken greedily by
    increasing difference, each stamp used once (TUM's associate.py, offset 0)."""
    import bisect

    ordered = sorted(second)
    candidates = []
    for a in first:
        lo = bisect.bisect_left(ordered, a - max_difference)
        for b in ordered[lo:]:
            if b >= a + max_difference:
                break
            if abs(a - b) < max_difference:
                candidates.append((abs(a - b), a, b))
    candidates.sort()
    matches: dict[float, float] = {}
    used: set[float] = set()
    for _, a, b in candidates:
        if a not in matches and b not in used:
            matches[a] = b
            used.add(b)
    return matches


def read_tum(scene_dir: str | Path, intrinsics_file: str | Path | None = None) -> FrameTable:
    scene = Path(scene_dir).resolve()
    fix = "list files inside the sequence folder, relative to it"
    rgb = read_stamped(scene / "rgb.txt")
    if not rgb:
        raise InputError(f"{scene / 'rgb.txt'}: lists no images; a TUM sequence needs 'timestamp rgb/NAME.png' lines")
    stamps = sorted(rgb)
    depth_file, gt_file = scene / "depth.txt", scene / "groundtruth.txt"
    depth = read_stamped(depth_file) if depth_file.is_file() else None
    gt = read_stamped(gt_file, 7) if gt_file.is_file() else None
    depth_of = associate(stamps, list(depth)) if depth is not None else {}
    gt_of = associate(stamps, list(gt)) if gt is not None else {}
    kept = [t for t in stamps if (depth is None or t in depth_of) and (gt is None or t in gt_of)]
    if not kept:
        raise InputError(
            f"{scene}: no colour frame has a depth image and a ground-truth pose within {MAX_DIFFERENCE_S} s; "
            "check the timestamps of rgb.txt, depth.txt and groundtruth.txt"
        )
    first_image = inside_folder(scene, rgb[kept[0]][0], f"{scene / 'rgb.txt'}", fix)
    intr = layout_intrinsics(intrinsics_file, first_image, LAYOUT, scene)
    frames = []
    for t in kept:
        image = inside_folder(scene, rgb[t][0], f"{scene / 'rgb.txt'} ({t})", fix)
        depth_path = None
        if depth is not None:
            depth_path = str(inside_folder(scene, depth[depth_of[t]][0], f"{depth_file} ({depth_of[t]})", fix))
        pose = None
        if gt is not None:
            vals = [float(v) for v in gt[gt_of[t]]]
            pose = pose_from_quaternion(vals[:3], vals[3:])
        frames.append(Frame(image.stem, str(image), depth_path, T_world_cam=pose, intrinsics=intr))
    return FrameTable(
        frames=frames,
        source_format="tum",
        depth_scale=DEPTH_SCALE if depth is not None else None,
        pose_convention="camera_to_world OpenCV (groundtruth.txt: t tx ty tz qx qy qz qw)" if gt else None,
        scene_dir=str(scene),
        extra={
            "input": input_description(
                LAYOUT,
                f"groundtruth.txt (associated within {MAX_DIFFERENCE_S} s)" if gt is not None else "SfM",
                "--intrinsics-file",
                "depth.txt (5000 per metre)" if depth is not None else "none",
            ),
            "pose_file": str(gt_file) if gt is not None else None,
            "unassociated": len(stamps) - len(kept),
        },
    )


READER = Reader("tum", read=lambda scene, req: read_tum(scene, req.intrinsics_file), detect=is_tum, order=44)
