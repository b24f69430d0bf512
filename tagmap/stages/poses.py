"""Stage 2, poses: the input's poses (SfM skipped, and the log says so) or pycolmap SfM in metres.

``options.poses``: ``auto`` uses given poses when every frame has one, else SfM; ``sfm`` ignores
given poses; ``sfm-aligned`` runs SfM and then moves the metric SfM result onto the given poses
with a similarity fitted to the camera centres (its residual scale, i.e. the error of SfM's own
metric scale, and the centre error are recorded), so a map from SfM is in the ground-truth frame
and comparable with it. A COLMAP model given as input needs ``scale`` or ``assume_metric``; its
points feed the mesh and depth statistics.

Writes ``poses.parquet`` (viewpoints without depth statistics), ``poses.json``, ``sfm_points.npz``
(SfM or input-model points, with the frames observing them) and, when SfM ran, the COLMAP model
under ``sparse/`` (in SfM's metric frame, before any alignment).
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.atomic import atomic_path, write_json_atomic
from tagmap.errors import InputError
from tagmap.stages import StageContext, StageOutputs, stage_file
from tagmap.stages.options import POSE_MODES, SfmOptions

UPSTREAM = ("ingest",)
POSES_FILE = "poses.parquet"
RECORD_FILE = "poses.json"
SFM_POINTS_FILE = "sfm_points.npz"
SPARSE_DIR = "sparse"
SFM_LEFTOVERS = ("database.db", "database.db-wal", "database.db-shm")  # large, not needed after mapping


def runs_in_child(options: SfmOptions, inputs: Mapping[str, Any]) -> bool:
    """In a child process when pycolmap runs (SfM, or the points of an input COLMAP model)."""
    frames = inputs["ingest"].frames()
    given = options.poses == "auto" and frames.has_poses and frames.has_intrinsics
    return not given or frames.source_format == "colmap"


@dataclass(frozen=True)
class Outputs(StageOutputs):
    poses_parquet: Path = stage_file(POSES_FILE)
    record_json: Path = stage_file(RECORD_FILE)
    sfm_points_npz: Path = stage_file(SFM_POINTS_FILE)
    sparse_dir: Path = stage_file(SPARSE_DIR)

    def viewpoints(self):
        from tagmap.artifacts import read_viewpoints

        return read_viewpoints(self.poses_parquet)

    def sfm_points(self) -> tuple[dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
        """``({"points", "viewers"}, {frame_id: points it observes})``, or Nones without points."""
        if not self.sfm_points_npz.exists():
            return None, None
        with np.load(self.sfm_points_npz) as z:
            by_frame = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("frame/")}
            points = {"points": z["points"], "viewers": z["viewers"]}
        return points, by_frame


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: SfmOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    frames = inputs["ingest"].frames()
    record = run_poses(frames, out_dir, options, final_dir=context.final_dir, log=context.note)
    summary = {k: record.get(k) for k in ("source", "sfm_ran", "n_registered", "n_frames", "scale_source", "message")}
    return Outputs.at(out_dir, summary)


def check_poses(frames) -> None:
    """Refuse NaN or non-rigid given poses with the frame named."""
    from tagmap.viewpoints import check_rigid

    for f in frames:
        if f.T_world_cam is None:
            continue
        reason = check_rigid(f.T_world_cam)
        if reason is not None:
            raise InputError(f"{f.image_path}: {reason} for frame {f.frame_id}; fix its pose file or pass --poses sfm")


def similarity_pose(T_world_cam: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A camera-to-world pose moved by the similarity x -> s R x + t (stays rigid)."""
    out = np.eye(4)
    out[:3, :3] = R @ T_world_cam[:3, :3]
    out[:3, 3] = s * R @ T_world_cam[:3, 3] + t
    return out


def _moved(path: str, tmp: Path, final: Path | None) -> str:
    """A path inside the temporary stage folder, as it will be after the rename to ``final``."""
    if final is None:
        return path
    try:
        return str(Path(final) / Path(path).relative_to(tmp))
    except ValueError:
        return path


def _viewpoints_from_poses(
    frames, poses: Mapping[str, np.ndarray], intrinsics: Mapping[str, Any], image_paths: Mapping[str, str] | None = None
):
    """Viewpoints of the posed frames (image paths relative to the scene folder when inside it)."""
    from tagmap.viewpoints import Viewpoint, ViewpointTable

    scene_dir = Path(frames.scene_dir) if frames.scene_dir else None
    vps = []
    for f in frames:
        if f.frame_id not in poses:
            continue
        image_path = (image_paths or {}).get(f.frame_id, f.image_path)
        if scene_dir is not None:
            with contextlib.suppress(ValueError):
                image_path = Path(image_path).resolve().relative_to(scene_dir.resolve()).as_posix()
        vps.append(Viewpoint(f.frame_id, image_path, poses[f.frame_id], intrinsics[f.frame_id]))
    return ViewpointTable.from_viewpoints(vps)


def _given_poses(frames, out_stage: Path, options: SfmOptions, record: dict[str, Any], log) -> Any:
    message = f"poses given by the input ({frames.source_format}); SfM skipped"
    log(message)
    poses = frames.poses()
    scale, scale_source = 1.0, f"given poses ({frames.pose_convention or frames.source_format}), metric"
    model = frames.extra.get("colmap_model") if frames.source_format == "colmap" else None
    if model is not None:
        # a COLMAP model is metric only when the user says so (or gives the scale)
        if options.scale is not None:
            scale, scale_source = float(options.scale), "given (--scale) on the input COLMAP model"
        elif options.assume_metric:
            scale_source = "metric_declared (--assume-metric) for the input COLMAP model"
        else:
            raise InputError(
                f"{model}: a COLMAP model has no metric scale; pass --scale (metres per model "
                "unit) or --assume-metric if it is already in metres"
            )
        poses = {fid: similarity_pose(T, scale, np.eye(3), np.zeros(3)) for fid, T in poses.items()}
        from tagmap.sfm import sfm_result_from_model

        points = sfm_result_from_model(model, frames, scale=scale, scale_source=scale_source)
        _write_sfm_points(out_stage, points, np.eye(4))  # mesh (Poisson) and depth statistics need them
        record["sfm_points_from"] = str(model)
    vt = _viewpoints_from_poses(frames, poses, frames.intrinsics())
    record.update(
        source="given",
        sfm_ran=False,
        message=message,
        scale=scale,
        scale_source=scale_source,
        n_registered=len(vt),
        n_frames=len(frames),
    )
    return vt


def _sfm_poses(frames, out_stage: Path, options: SfmOptions, record: dict[str, Any], final_dir, log) -> Any:
    from dataclasses import replace

    from tagmap.sfm import run_sfm, similarity_align

    sfm_frames = frames.with_frames([replace(f, T_world_cam=None) for f in frames])
    result = run_sfm(sfm_frames, out_stage, options)
    for leftover in SFM_LEFTOVERS:
        (out_stage / leftover).unlink(missing_ok=True)
    poses = dict(result.poses)
    summary = result.summary()
    summary.pop("model_dir", None)
    record.update(
        source="sfm",
        sfm_ran=True,
        scale=float(result.scale),
        scale_source=result.scale_source,
        n_registered=len(poses),
        n_frames=len(frames),
        unregistered=list(result.unregistered),
        sfm=summary,
        message=f"SfM registered {len(poses)}/{len(frames)} frames (scale {result.scale:.4g}, {result.scale_source})",
    )
    log(record["message"])
    if not (frames.world_up and options.poses == "sfm-aligned"):
        record["world_up"] = None
    if options.poses == "sfm-aligned":
        given = frames.poses()
        common = [fid for fid in poses if fid in given]
        if len(common) < 3:
            raise InputError(
                f"{frames.scene_dir}: --poses sfm-aligned needs given poses for at least 3 registered frames"
            )
        src = np.stack([poses[f][:3, 3] for f in common])
        dst = np.stack([given[f][:3, 3] for f in common])
        s, R, t = similarity_align(src, dst)
        poses = {fid: similarity_pose(T, s, R, t) for fid, T in poses.items()}
        err = np.linalg.norm(np.stack([poses[f][:3, 3] for f in common]) - dst, axis=1)
        S = np.eye(4)
        S[:3, :3], S[:3, 3] = s * R, t
        record.update(
            aligned_to_given=True,
            alignment_residual_scale=s,
            alignment_median_centre_error_m=float(np.median(err)),
            scale=float(result.scale) * s,
            scale_source=f"{result.scale_source}, then a similarity fit to the given poses (residual scale {s:.4f})",
            points_transform=S.reshape(16).tolist(),
        )
        log(
            f"SfM aligned to the given poses: residual scale {s:.4f}, "
            f"median camera-centre error {np.median(err) * 100:.1f} cm"
        )
    image_paths = {fid: _moved(p, out_stage, final_dir) for fid, p in result.image_paths.items()}
    vt = _viewpoints_from_poses(frames, poses, dict(result.intrinsics), image_paths)
    transform = np.asarray(record.get("points_transform", np.eye(4).reshape(16))).reshape(4, 4)
    _write_sfm_points(out_stage, result, transform)
    return vt


def run_poses(frames, out_stage: Path, options: SfmOptions, final_dir: Path | None = None, log=print) -> dict:
    """Camera poses of ``frames`` into ``out_stage``; returns the record written to ``poses.json``."""
    from tagmap.artifacts import write_viewpoints

    if options.poses not in POSE_MODES:
        raise InputError(f"--poses {options.poses!r}: unknown; use one of {', '.join(POSE_MODES)}")
    check_poses(frames)
    record: dict[str, Any] = {
        "mode": options.poses,
        "world_up": frames.world_up,
        "world_up_source": frames.extra.get("world_up_source"),
    }
    if options.poses == "auto" and frames.has_poses and frames.has_intrinsics:
        vt = _given_poses(frames, out_stage, options, record, log)
    else:
        vt = _sfm_poses(frames, out_stage, options, record, final_dir, log)
    write_viewpoints(out_stage / POSES_FILE, vt)
    write_json_atomic(out_stage / RECORD_FILE, record)
    return record


def _write_sfm_points(out_stage: Path, result, transform: np.ndarray) -> None:
    """Keep the SfM points (world, metric) and which frames observe them, for stages 3 and 4."""
    from tagmap.mesh import sfm_points_with_viewers

    arrays = {}
    for fid, pts in result.points_by_frame().items():
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        arrays[f"frame/{fid}"] = pts @ transform[:3, :3].T + transform[:3, 3]
    pts, viewers = sfm_points_with_viewers(result)
    arrays["points"] = np.asarray(pts, dtype=np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]
    arrays["viewers"] = np.asarray(viewers, dtype=np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]
    with atomic_path(out_stage / SFM_POINTS_FILE, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)
