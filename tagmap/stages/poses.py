"""Stage 2, poses: the input's poses (SfM skipped, and the log says so) or pycolmap SfM in metres.

``options.poses``: ``auto`` uses given poses when every frame has one, else SfM; ``sfm`` ignores
given poses; ``sfm-aligned`` runs SfM and then moves the metric SfM result onto the given poses
with a similarity fitted to the camera centres (its residual scale, i.e. the error of SfM's own
metric scale, and the centre error are recorded), so a map from SfM is in the ground-truth frame
and comparable with it. A COLMAP model given as input takes ``scale``, ``assume_metric`` or a scale
estimated from its geometry (``tagmap.sfm.cues``); its points feed the mesh and depth statistics.

Also recorded (``poses.json``, then the manifest): ``metric_scale`` (value, source ``depth | given |
prior | assumed``, cues, uncertainty), the world up of a model without gravity (from the cameras,
the dominant plane and the floor, ``world_up_source``) and the geometry sanity report
(``tagmap.sfm.sanity``), whose first error fails the stage.

Writes ``poses.parquet`` (viewpoints without depth statistics), ``poses.json``, ``sfm_points.npz``
(SfM or input-model points, their colours and the frames observing them) and, when SfM ran, the COLMAP model
under ``sparse/`` (in SfM's metric frame, before any alignment).
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagmap.errors import InputError
from tagmap.mapdir.atomic import atomic_path, write_json_atomic
from tagmap.sfm.options import POSE_MODES, PosesOptions
from tagmap.stages import StageContext, StageOutputs, stage_file

UPSTREAM = ("ingest",)
POSES_FILE = "poses.parquet"
RECORD_FILE = "poses.json"
SFM_POINTS_FILE = "sfm_points.npz"
SPARSE_DIR = "sparse"
SFM_LEFTOVERS = ("database.db", "database.db-wal", "database.db-shm")  # large, not needed after mapping


def runs_in_child(options: PosesOptions, inputs: Mapping[str, Any]) -> bool:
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
        from tagmap.mapdir.artifacts import read_viewpoints

        return read_viewpoints(self.poses_parquet)

    def sfm_points(self) -> tuple[dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
        """``({"points", "viewers"}, {frame_id: points it observes})``, or Nones without points."""
        if not self.sfm_points_npz.exists():
            return None, None
        with np.load(self.sfm_points_npz) as z:
            by_frame = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("frame/")}
            points = {"points": z["points"], "viewers": z["viewers"]}
            if "rgb" in z.files:
                points["rgb"] = z["rgb"]
        return points, by_frame


def read(stage_dir: Path) -> Outputs:
    return Outputs.at(stage_dir)


def run(options: PosesOptions, inputs: Mapping[str, Any], out_dir: Path, context: StageContext) -> Outputs:
    frames = inputs["ingest"].frames()
    record = run_poses(frames, out_dir, options, final_dir=context.final_dir, log=context.note)
    keys = ("source", "sfm_ran", "n_registered", "n_frames", "scale_source", "message")
    summary = {k: record.get(k) for k in keys}
    summary["metric_scale_source"] = (record.get("metric_scale") or {}).get("source")
    summary["geometry_warnings"] = len((record.get("geometry") or {}).get("warnings", []))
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


def _given_poses(frames, out_stage: Path, options: PosesOptions, record: dict[str, Any], log) -> Any:
    message = f"poses given by the input ({frames.source_format}); SfM skipped"
    log(message)
    poses = frames.poses()
    scale, scale_source = 1.0, f"given poses ({frames.pose_convention or frames.source_format}), metric"
    metric: dict[str, Any] = {"value": 1.0, "source": "given", "cues": [], "uncertainty": None}
    metric["note"] = "the input's poses, in metres"
    model = frames.extra.get("colmap_model") if frames.source_format == "colmap" else None
    points = None
    if model is not None:
        from tagmap.sfm import sfm_result_from_model
        from tagmap.sfm.scale import MetricScale

        # a COLMAP model is metric only when the user says so, gives the scale, or its geometry shows it
        points = sfm_result_from_model(model, frames)
        if options.scale is not None:
            scale, scale_source = float(options.scale), "given (--scale) on the input COLMAP model"
            found = MetricScale(scale, "given")
        elif options.assume_metric:
            scale_source = "metric_declared (--assume-metric) for the input COLMAP model"
            found = MetricScale(1.0, "metric_declared")
        else:
            from tagmap.sfm.cues import estimate_scale

            prior = estimate_scale(points.poses, points.points_xyz, str(model), options.camera_height_m)
            found = MetricScale(prior.scale, "prior", prior=prior, uncertainty=prior.uncertainty)
            scale, scale_source = prior.scale, "prior (scale cues) on the input COLMAP model"
            if frames.world_up is None:
                record.update(world_up=[float(v) for v in prior.up.vector], world_up_source=prior.up.source)
        metric = found.to_dict()
        log(found.describe())
        poses = {fid: similarity_pose(T, scale, np.eye(3), np.zeros(3)) for fid, T in poses.items()}
        points = sfm_result_from_model(model, frames, scale=scale, scale_source=scale_source)
        _write_sfm_points(out_stage, points, np.eye(4))  # mesh (Poisson) and depth statistics need them
        record["sfm_points_from"] = str(model)
    elif not frames.has_depth:
        points = _triangulate(frames, out_stage, options, record, log)
    vt = _viewpoints_from_poses(frames, poses, frames.intrinsics())
    record.update(
        source="given",
        sfm_ran=False,
        message=message,
        scale=scale,
        scale_source=scale_source,
        metric_scale=metric,
        n_registered=len(vt),
        n_frames=len(frames),
    )
    record["geometry"] = _geometry(
        frames,
        options,
        record,
        poses,
        None if points is None else points.points_xyz,
        reprojection=None if points is None else points.reprojection,
        metric=metric["source"] != "assumed",
        up_given=frames.world_up is not None,
    )
    return vt


def _triangulate(frames, out_stage: Path, options: PosesOptions, record: dict[str, Any], log):
    """Given poses, no depth: points triangulated with the poses fixed, for the mesh, the far
    planes and the geometry report (returned); frames that see fewer than ``MIN_POINTS_PER_FRAME``
    get the default far plane later."""
    from tagmap.depth import DEFAULT_FAR_M
    from tagmap.sfm.triangulate import MIN_POINTS_PER_FRAME, triangulate_known_poses

    result = triangulate_known_poses(frames, out_stage / "triangulation", options.sfm_max_image_size, options.sfm_seed)
    for leftover in SFM_LEFTOVERS:
        (out_stage / "triangulation" / leftover).unlink(missing_ok=True)
    seen = result.points_by_frame()
    counts = {f.frame_id: len(seen.get(f.frame_id, ())) for f in frames}
    with_points = sorted(fid for fid, n in counts.items() if n >= MIN_POINTS_PER_FRAME)
    record["triangulated"] = {
        "n_points": int(len(result.points_xyz)),
        "points_per_frame": counts,
        "frames_with_points": len(with_points),
        "min_points_per_frame": MIN_POINTS_PER_FRAME,
        "default_far_m": DEFAULT_FAR_M,
    }
    if len(result.points_xyz):
        keep = np.isin(result.obs_frame.astype(str), with_points)
        result.obs_point, result.obs_frame = result.obs_point[keep], result.obs_frame[keep]
        _write_sfm_points(out_stage, result, np.eye(4))
    log(
        f"no depth: {len(result.points_xyz)} points triangulated with the given poses fixed; "
        f"{len(with_points)}/{len(frames)} frames see at least {MIN_POINTS_PER_FRAME} of them"
        + (f", the others get the default far plane {DEFAULT_FAR_M:g} m" if len(with_points) < len(frames) else "")
    )
    return result


def _geometry(
    frames,
    options: PosesOptions,
    record: Mapping[str, Any],
    poses: Mapping[str, np.ndarray],
    points: np.ndarray | None,
    *,
    reprojection=None,
    focals=None,
    groups=(),
    metric: bool = True,
    planes=None,
    up_given: bool = False,
) -> dict[str, Any]:
    """The geometry sanity report (``tagmap.sfm.sanity``) of the posed frames, in metres; its first
    error fails the stage (one line), its warnings stay in the record and the manifest.
    ``up_given``: the record's world up is the input's (cameras may then be under the floor)."""
    from tagmap.errors import TagmapError
    from tagmap.sfm.gravity import angle_deg, floor_and_ceiling, up_from_cameras
    from tagmap.sfm.sanity import geometry_report

    centres = np.array([T[:3, 3] for T in poses.values()]).reshape(-1, 3)
    up = record.get("world_up")
    cameras_up = None
    if up is not None and up_given and poses:
        cameras_up = angle_deg(up_from_cameras(np.stack([T[:3, :3] for T in poses.values()])), np.asarray(up))
    heights = None
    if up is not None and points is not None and len(points):
        fc = planes or floor_and_ceiling(np.asarray(up, dtype=np.float64), centres, points, under_cameras=not up_given)
        if fc.floor is not None:
            heights = fc.camera_heights - fc.floor.height
    report = geometry_report(
        str(frames.scene_dir),
        n_frames=len(frames),
        centres=centres,
        points=points,
        reprojection=reprojection,
        focals=focals,
        camera_groups=groups,
        camera_to_floor_m=heights,
        floor_known_up=up_given,
        cameras_up_deg=cameras_up,
        max_scene_extent_m=options.max_scene_extent_m,
        metric=metric,
    )
    if report["errors"]:
        raise TagmapError(report["errors"][0])
    return report


def _sfm_poses(frames, out_stage: Path, options: PosesOptions, record: dict[str, Any], final_dir, log) -> Any:
    from dataclasses import replace

    from tagmap.sfm import run_sfm, similarity_align

    sfm_frames = frames.with_frames([replace(f, T_world_cam=None) for f in frames])
    result = run_sfm(sfm_frames, out_stage, options)
    for leftover in SFM_LEFTOVERS:
        (out_stage / leftover).unlink(missing_ok=True)
    poses = dict(result.poses)
    summary = result.summary()
    summary.pop("model_dir", None)
    metric = result.metric
    record.update(
        source="sfm",
        sfm_ran=True,
        scale=float(result.scale),
        scale_source=result.scale_source,
        metric_scale=metric.to_dict(),
        n_registered=len(poses),
        n_frames=len(frames),
        unregistered=list(result.unregistered),
        sfm=summary,
        message=f"SfM registered {len(poses)}/{len(frames)} frames (scale {result.scale:.4g}, {result.scale_source})",
    )
    log(record["message"])
    log(metric.describe())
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
    S = np.asarray(record.get("points_transform", np.eye(4).reshape(16))).reshape(4, 4)
    points_world = result.points_xyz @ S[:3, :3].T + S[:3, 3]
    planes = None
    up_given = bool(frames.world_up) and options.poses == "sfm-aligned"
    if not up_given:
        # no gravity in an SfM frame: up from the cameras, the dominant plane and the floor
        from tagmap.sfm.gravity import up_and_floor

        if metric.prior is not None and options.poses != "sfm-aligned":
            up, planes = metric.prior.up, _metric_planes(metric.prior.planes, metric.metres_per_unit)
        else:
            up, planes = up_and_floor(poses, points_world)
        record.update(world_up=[float(v) for v in up.vector], world_up_source=up.source)
    record["geometry"] = _geometry(
        frames,
        options,
        record,
        poses,
        points_world,
        reprojection=result.reprojection,
        focals=result.focal_lengths,
        groups=result.camera_groups,
        metric=metric.source != "metric_declared",
        planes=planes,
        up_given=up_given,
    )
    image_paths = {fid: _moved(p, out_stage, final_dir) for fid, p in result.image_paths.items()}
    vt = _viewpoints_from_poses(frames, poses, dict(result.intrinsics), image_paths)
    _write_sfm_points(out_stage, result, S)
    return vt


def _metric_planes(planes, metres_per_unit: float):
    """A model-unit ``FloorCeiling`` in metres."""
    from dataclasses import replace

    def scaled(p):
        return None if p is None else replace(p, height=p.height * metres_per_unit)

    return replace(
        planes,
        floor=scaled(planes.floor),
        ceiling=scaled(planes.ceiling),
        tolerance=planes.tolerance * metres_per_unit,
        camera_heights=planes.camera_heights * metres_per_unit,
    )


def run_poses(frames, out_stage: Path, options: PosesOptions, final_dir: Path | None = None, log=print) -> dict:
    """Camera poses of ``frames`` into ``out_stage``; returns the record written to ``poses.json``."""
    from tagmap.mapdir.artifacts import write_viewpoints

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
    pts, viewers, rgb = sfm_points_with_viewers(result, with_colours=True)
    arrays["points"] = np.asarray(pts, dtype=np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]
    arrays["viewers"] = np.asarray(viewers, dtype=np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]
    if rgb is not None:
        arrays["rgb"] = rgb  # colours of the Poisson mesh of a map without depth
    with atomic_path(out_stage / SFM_POINTS_FILE, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)
