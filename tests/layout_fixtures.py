"""Scan layouts without a sample in ../shared/data, written from a generated apartment.

Each writer renders the same walk through a procedural apartment (``tagmap.scenes.procedural``)
and stores it the way the format's own description says (sources named per writer), so a reader
that gets a convention wrong (axes, pose direction, depth scale, quaternion order) returns poses,
intrinsics or depths that differ from the generator's ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from tagmap.scenes.procedural import generate_apartment, walkthrough_poses
from tagmap.scenes.procedural.render import Renderer
from tagmap.viewpoints import Intrinsics

GL = np.diag([1.0, -1.0, -1.0, 1.0])
# the generator's world (+z up) to ARKit's (+y up, gravity): x stays, y_arkit = z, z_arkit = -y
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


@dataclass
class Render:
    rgb: list[np.ndarray]
    depth_m: list[np.ndarray]  # z-depth in metres, 0 = no hit
    poses: np.ndarray  # (N, 4, 4) camera-to-world, OpenCV axes, the generator's world
    intrinsics: Intrinsics


def render(intrinsics: Intrinsics, n_frames: int = 6, seed: int = 2, depth_scale: float = 1.0) -> Render:
    """``n_frames`` along the walk of a one-room apartment; depth rendered at ``depth_scale`` x the size."""
    apartment = generate_apartment(seed=seed, n_rooms=1)
    poses = walkthrough_poses(apartment, n_frames)
    rgb = [Renderer(apartment, intrinsics).render(T)[0] for T in poses]
    dk = intrinsics.scaled(round(intrinsics.width * depth_scale), round(intrinsics.height * depth_scale))
    depth = [Renderer(apartment, dk).render(T)[1] for T in poses]
    return Render(rgb, depth, poses, intrinsics)


def quaternion_xyzw(R: np.ndarray) -> list[float]:
    """A rotation matrix as (qx, qy, qz, qw), qw >= 0 (written independently of the readers)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()  # scipy's order: x, y, z, w
    return list(q if q[3] >= 0 else -q)


def _png16(path: Path, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.clip(np.round(values), 0, 65535).astype(np.uint16)).save(path)


def _rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, quality=95)


def write_scannet_sens(root: Path, r: Render, align: np.ndarray, lost: int | None = None) -> Path:
    """ScanNet's SensReader export (ScanNet ``SensReader/python``: color/N.jpg, depth/N.png mm,
    pose/N.txt 4x4 camera-to-world, intrinsic/intrinsic_color.txt 4x4) plus the scene's meta
    file ``<scene>.txt`` with ``axisAlignment``. The stored poses are in the *unaligned* frame:
    ``inv(align) @ T``. Frame ``lost`` gets ScanNet's ``-inf`` pose."""
    K = np.eye(4)
    K[:3, :3] = [[r.intrinsics.fx, 0, r.intrinsics.cx], [0, r.intrinsics.fy, r.intrinsics.cy], [0, 0, 1]]
    (root / "intrinsic").mkdir(parents=True)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    (root / "pose").mkdir()
    for i, T in enumerate(r.poses):
        _rgb(root / "color" / f"{i}.jpg", r.rgb[i])
        _png16(root / "depth" / f"{i}.png", r.depth_m[i] * 1000.0)
        stored = np.full((4, 4), -np.inf) if i == lost else np.linalg.inv(align) @ T
        np.savetxt(root / "pose" / f"{i}.txt", stored)
    (root / "scene0999_00.txt").write_text(
        "axisAlignment = " + " ".join(f"{v:.9g}" for v in align.reshape(16)) + "\ncolorHeight = 968\n"
    )
    return root


def write_replica(root: Path, r: Render) -> Path:
    """NICE-SLAM's Replica (cvg/nice-slam ``src/utils/datasets.py``, ``configs/Replica/replica.yaml``):
    results/frameNNNNNN.jpg, results/depthNNNNNN.png (6553.5 per metre), traj.txt one row-major
    4x4 camera-to-world per line (OpenCV axes)."""
    lines = []
    for i, T in enumerate(r.poses):
        _rgb(root / "results" / f"frame{i:06d}.jpg", r.rgb[i])
        _png16(root / "results" / f"depth{i:06d}.png", r.depth_m[i] * 6553.5)
        lines.append(" ".join(f"{v:.12g}" for v in T.reshape(16)))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    return root


def write_stray(root: Path, r: Render, low_confidence_box: tuple[int, int, int, int] | None = None) -> Path:
    """Stray Scanner (strayrobots/scanner ``docs/format.md``; the app's ``OdometryEncoder.swift``
    writes the ARKit camera's quaternion times a half turn about x, i.e. the OpenCV camera):
    rgb.mp4 (HEVC), depth/NNNNNN.png mm, confidence/NNNNNN.png (0..2), odometry.csv with a header,
    camera_matrix.csv. World: ARKit's, +y up (``Z_UP_TO_Y_UP`` of the generator's)."""
    import av

    root.mkdir(parents=True)
    k = r.intrinsics
    with av.open(str(root / "rgb.mp4"), "w") as container:
        stream = container.add_stream("libx265", rate=30)
        stream.width, stream.height, stream.pix_fmt = k.width, k.height, "yuv420p"
        stream.options = {"crf": "12", "x265-params": "log-level=error"}
        for rgb in r.rgb:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    rows = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i, T in enumerate(r.poses):
        T_arkit_gl = Z_UP_TO_Y_UP @ T @ GL  # what ARKit reports: OpenGL camera axes
        R_written = T_arkit_gl[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # q_WA * q_AC (q_AC: half turn about x)
        q = quaternion_xyzw(R_written)
        x, y, z = T_arkit_gl[:3, 3]
        rows.append(f"{100 + i / 30:.6f}, {i:06d}, {x}, {y}, {z}, {q[0]}, {q[1]}, {q[2]}, {q[3]}")
        _png16(root / "depth" / f"{i:06d}.png", r.depth_m[i] * 1000.0)
        conf = np.full(r.depth_m[i].shape, 2, dtype=np.uint8)
        if low_confidence_box is not None:
            x0, y0, x1, y1 = low_confidence_box
            conf[y0:y1, x0:x1] = 0
        (root / "confidence").mkdir(exist_ok=True)
        Image.fromarray(conf).save(root / "confidence" / f"{i:06d}.png")
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    (root / "camera_matrix.csv").write_text(f"{k.fx}, 0.0, {k.cx}\n0.0, {k.fy}, {k.cy}\n0.0, 0.0, 1.0\n")
    return root


def write_tum(root: Path, r: Render, t0: float = 1305031102.175304) -> dict[str, float]:
    """TUM RGB-D (the benchmark's "file formats" page, cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):
    rgb.txt / depth.txt ``timestamp filename``, groundtruth.txt ``timestamp tx ty tz qx qy qz qw``
    (camera-to-world), depth PNG 5000 per metre, three ``#`` header lines each. Depth lags colour
    by 5 ms; ground truth runs at 100 Hz with a decoy 15 ms after each true stamp (within the 20 ms
    window, so only the nearest-first association picks the right one). The last colour frame has
    no depth within 20 ms. Returns colour timestamp -> frame index."""
    root.mkdir(parents=True)
    rgb_lines = ["# color images", "# file: 'fixture.bag'", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: 'fixture.bag'", "# timestamp filename"]
    gt_lines = ["# ground truth trajectory", "# file: 'fixture.bag'", "# timestamp tx ty tz qx qy qz qw"]
    stamps = {}
    for i, T in enumerate(r.poses):
        t = t0 + i / 30.0
        stamps[round(t, 6)] = i
        _rgb(root / "rgb" / f"{t:.6f}.png", r.rgb[i])
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i < len(r.poses) - 1:
            _png16(root / "depth" / f"{t + 0.005:.6f}.png", r.depth_m[i] * 5000.0)
            depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        q = quaternion_xyzw(T[:3, :3])
        gt_lines.append(f"{t + 0.002:.4f} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} {q[0]} {q[1]} {q[2]} {q[3]}")
        decoy = T.copy()
        decoy[:3, 3] += 0.5
        x, y, z = decoy[:3, 3]
        gt_lines.append(f"{t + 0.015:.4f} {x:.6f} {y:.6f} {z:.6f} {q[0]} {q[1]} {q[2]} {q[3]}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return stamps


def rotation_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    R = A[:3, :3].T @ B[:3, :3]
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
