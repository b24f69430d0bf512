"""SfM with metric scale: constructed cases for the maths, real image sets for pycolmap.

Real-data runs stay small (<= 30 frames, <= 640 px) to keep CI time low; the figures they print
(-s) are quoted in the closing notes.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tagmap.depth import viewpoint_depth_stats
from tagmap.errors import InputError, TagmapError
from tagmap.frames import DroppedFrame, Frame, FrameTable
from tagmap.ingest import ingest_scene
from tagmap.sfm import SfmResult, robust_scale, run_sfm, sample_depth_at, similarity_align
from tagmap.stages.options import PosesOptions


def _rotation(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def apply_sfm(frames: FrameTable, result: SfmResult) -> FrameTable:
    """The frame table with SfM poses, PINHOLE intrinsics and (undistorted) image paths; frames
    SfM did not register are dropped (a test helper: the pipeline keeps SfM results as viewpoints)."""
    kept, dropped = [], list(frames.dropped)
    for f in frames:
        if f.frame_id in result.poses:
            image = result.image_paths.get(f.frame_id, f.image_path)
            kept.append(
                Frame(
                    f.frame_id,
                    image,
                    f.depth_path,
                    f.labels_path,
                    result.poses[f.frame_id],
                    result.intrinsics[f.frame_id],
                )
            )
        else:
            dropped.append(DroppedFrame(f.frame_id, f.image_path, "not registered by SfM"))
    return frames.with_frames(kept, dropped=dropped, world_up=None)


def centre_errors(result: SfmResult, gt_table) -> tuple[float, np.ndarray]:
    """Similarity scale to ground truth and camera-centre errors (m) after that fit."""
    ids = sorted(result.poses)
    src = np.array([result.poses[i][:3, 3] for i in ids])
    dst = np.array([gt_table.by_id(i).T_world_cam[:3, 3] for i in ids])
    s, R, t = similarity_align(src, dst)
    return s, np.linalg.norm(s * src @ R.T + t - dst, axis=1)


# --- constructed cases ---------------------------------------------------------------------------


def test_similarity_align_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (20, 3))
    R = _rotation([1, 2, 3], 0.7)
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = similarity_align(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1, -2, 0.5])
    # a mirrored target still yields a proper rotation (det +1), never a reflection
    s2, R2, _ = similarity_align(src, dst * np.array([1, 1, -1]))
    assert np.linalg.det(R2) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        similarity_align(src[:2], dst[:2])


def test_robust_scale_rejects_outliers():
    rng = np.random.default_rng(1)
    z = rng.uniform(0.5, 3.0, 1000)
    d = 0.2 * z * np.exp(rng.normal(0, 0.01, z.size))  # 1 % noise
    bad = rng.random(z.size) < 0.3
    d[bad] = rng.uniform(0.05, 5.0, bad.sum())  # 30 % gross outliers (wrong surface, edges)
    d[:50] = 0.0  # invalid sensor depth is ignored
    fit = robust_scale(d, z)
    assert fit.scale == pytest.approx(0.2, rel=0.005)
    assert fit.n_samples == 950 and fit.n_inliers < 0.85 * fit.n_samples
    with pytest.raises(TagmapError, match="cannot fit a metric scale"):
        robust_scale(d[:60], z[:60])


def test_sample_depth_at_skips_depth_edges():
    depth = np.full((20, 20), 2.0, np.float32)
    depth[:, 10:] = 4.0  # a depth edge at column 10
    depth[15, 15] = 0.0  # a hole
    xy = np.array([[5.5, 5.5], [9.7, 5.0], [14.5, 5.5], [15.2, 15.9], [0.5, 0.5]])
    out = sample_depth_at(depth, xy)
    assert np.allclose(out, [2.0, 0.0, 4.0, 0.0, 0.0])  # edge, hole and image border are invalid


def test_bad_scale_is_refused_before_any_work_and_auto_is_the_default(tmp_path):
    for i in range(3):
        Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / f"{i}.png")
    frames = ingest_scene(tmp_path, progress=False)
    with pytest.raises(InputError, match="--scale must be a positive"):
        run_sfm(frames, tmp_path / "work", PosesOptions(scale=-1.0), progress=False)
    assert not (tmp_path / "work").exists()
    # --scale stays an optional float; unset or the literal "auto": from depth, else estimated
    assert PosesOptions().scale is None and PosesOptions(scale="auto").scale is None
    assert PosesOptions(scale="AUTO").scale is None
    assert PosesOptions(scale="0.25").scale == 0.25
    with pytest.raises(InputError, match="--scale 'big': scale expects a number"):
        PosesOptions(scale="big")


def test_unmatchable_images_give_input_error(tmp_path):
    rng = np.random.default_rng(2)
    scene = tmp_path / "noise"
    scene.mkdir()
    for i in range(4):
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(scene / f"{i}.png")
    frames = ingest_scene(scene, progress=False)
    with pytest.raises(InputError) as e:
        run_sfm(frames, tmp_path / "work", PosesOptions(scale=1.0, sfm_max_image_size=160), progress=False)
    assert str(scene) in str(e.value) and "\n" not in str(e.value)


# --- real data ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sevenscenes_sfm(sevenscenes, tmp_path_factory):
    """25 7-Scenes frames spread over the whole trajectory, images + depth + K, poses withheld."""
    gt = ingest_scene(sevenscenes, stride=8, progress=False)
    frames = ingest_scene(sevenscenes, stride=8, ignore_poses=True, progress=False)
    work = tmp_path_factory.mktemp("sfm7")
    result = run_sfm(frames, work, PosesOptions(sfm_max_image_size=640), progress=False)
    return gt, frames, result, work


def test_sevenscenes_sfm_metric_from_depth(sevenscenes_sfm):
    gt, frames, result, _ = sevenscenes_sfm
    assert len(frames) == 25 and not frames.has_poses
    assert result.n_registered >= 0.95 * len(frames)
    assert result.scale_source == "depth_fit"
    s_gt, err = centre_errors(result, gt)
    print(
        f"\n7-Scenes SfM: {result.n_registered}/{len(frames)} registered, median centre error "
        f"{100 * np.median(err):.1f} cm (max {100 * err.max():.1f}), fitted scale {result.scale:.4f}, "
        f"similarity scale to GT {s_gt:.4f}, scale fit {result.scale_fit}"
    )
    assert np.median(err) <= 0.05
    assert abs(s_gt - 1.0) <= 0.02  # the depth-fitted model is metric to within 2 %
    assert result.scale_fit["n_inliers"] > 1000
    reproj = [r["mean_error_px"] for r in result.reprojection.values()]
    assert np.median(reproj) < 2.0
    assert all(k.width == 640 and k.height == 480 for k in result.intrinsics.values())


def test_sevenscenes_sfm_outputs_persist_and_agree(sevenscenes_sfm):
    import pycolmap

    gt, frames, result, work = sevenscenes_sfm
    rec = pycolmap.Reconstruction()
    rec.read(str(work / "sparse"))
    assert rec.num_reg_images() == result.n_registered
    for im in rec.images.values():
        fid = im.name.split("/")[-1].split(".color")[0]
        assert np.allclose(im.projection_center(), result.poses[fid][:3, 3], atol=1e-9)  # written model is metric
    posed = apply_sfm(frames, result)
    assert posed.has_poses and len(posed) == result.n_registered
    # SfM-point depths agree with the sensor: both are metric
    by_frame = result.points_by_frame()
    no_depth = [type(f)(f.frame_id, f.image_path, None, None, f.T_world_cam, f.intrinsics) for f in posed]
    from_points = viewpoint_depth_stats(no_depth, sfm_points=by_frame, progress=False)
    from_sensor = viewpoint_depth_stats(posed, progress=False)
    ratio = np.median([from_points[i].median / from_sensor[i].median for i in from_points])
    assert from_points[posed[0].frame_id].source == "sfm_points" and 0.85 < ratio < 1.15


def test_tum_office_images_only_with_scale(shared_data, tmp_path):
    frames = ingest_scene(shared_data / "tum_fr3_office_superglue" / "rgb", progress=False)
    result = run_sfm(frames, tmp_path, PosesOptions(scale=2.0, sfm_max_image_size=640), progress=False)
    print(f"\nTUM office: {result.n_registered}/{len(frames)} registered, cameras {result.options['camera_models']}")
    assert result.n_registered >= 16 and result.scale_source == "given" and result.scale == 2.0
    # unknown intrinsics -> SIMPLE_RADIAL estimated, undistorted to PINHOLE copies of the images
    assert result.options["camera_models"] == ["SIMPLE_RADIAL"]
    k = next(iter(result.intrinsics.values()))
    assert 400 < k.fx < 700 and abs(k.fx - k.fy) < 1e-6
    first = next(iter(result.image_paths.values()))
    assert "undistorted" in first and Image.open(first).size == (k.width, k.height)
    # the undistorted output is itself a COLMAP scene (COLMAP 4 binary model + images) that ingests
    again = ingest_scene(tmp_path / "undistorted", progress=False)
    assert again.source_format == "colmap" and len(again) == result.n_registered
    for f in again:
        assert np.allclose(f.T_world_cam, result.poses[f.frame_id], atol=1e-6)
        assert f.intrinsics == result.intrinsics[f.frame_id]
    # no depth: Poisson mesh on the SfM points; its raycast depths agree with the points' depths
    from tagmap.mesh import build_mesh

    posed = apply_sfm(frames, result)
    mesh = build_mesh(posed, sfm=result, progress=False)
    assert len(mesh.triangles) > 1000
    from_mesh = viewpoint_depth_stats(posed, mesh=mesh, progress=False)
    from_points = viewpoint_depth_stats(posed, sfm_points=result.points_by_frame(), progress=False)
    ratio = np.median([from_mesh[f].median / from_points[f].median for f in posed.frame_ids])
    print(f"TUM Poisson mesh: {len(mesh.triangles)} triangles, mesh/points median depth ratio {ratio:.3f}")
    assert {s.source for s in from_mesh.values()} == {"mesh_raycast"} and 0.8 < ratio < 1.25


def test_sacre_coeur_per_image_cameras(shared_data, tmp_path):
    frames = ingest_scene(shared_data / "sacre_coeur_hloc" / "mapping", progress=False)
    result = run_sfm(frames, tmp_path, PosesOptions(assume_metric=True, sfm_max_image_size=640), progress=False)
    print(f"\nSacre Coeur: {result.n_registered}/{len(frames)} registered, {len(result.points_xyz)} points")
    assert result.n_registered >= 8 and result.scale_source == "metric_declared"
    sizes = {(k.width, k.height, round(k.fx)) for k in result.intrinsics.values()}
    assert len(sizes) > 1  # internet photos: one camera per image


@pytest.mark.slow
def test_sevenscenes_100_frames_sequential(sevenscenes, tmp_path):
    gt = ingest_scene(sevenscenes, stride=2, progress=False)
    frames = ingest_scene(sevenscenes, stride=2, ignore_poses=True, progress=False)
    result = run_sfm(frames, tmp_path, PosesOptions(sfm_matching="auto"), progress=False)
    s_gt, err = centre_errors(result, gt)
    print(
        f"\n7-Scenes 100 frames sequential: {result.n_registered}/100, median {100 * np.median(err):.1f} cm, s_gt "
        f"{s_gt:.4f}"
    )
    assert result.options["matching"] == "sequential"
    assert result.n_registered >= 95 and np.median(err) <= 0.05 and abs(s_gt - 1) <= 0.02


def test_sfm_result_from_a_given_colmap_model(shared_data):
    """Maupertuis: points, observations and reprojection errors as COLMAP reports them."""
    from tagmap.readers.colmap_model import find_model_dir
    from tagmap.sfm import sfm_result_from_model

    scene = shared_data / "maupertuis_colmap_kapture"
    frames = ingest_scene(scene, progress=False)
    result = sfm_result_from_model(find_model_dir(scene), frames)
    assert result.n_registered == 4 and len(result.points_xyz) == 1039
    assert len(result.obs_point) == 3355  # "num_observations" of the model
    errs = np.concatenate([[r["mean_error_px"]] * r["n_points"] for r in result.reprojection.values()])
    assert 0.2 < errs.mean() < 0.5  # the model's mean reprojection error is 0.34 px
    assert all(np.allclose(result.poses[f.frame_id], f.T_world_cam) for f in frames)
    by_frame = result.points_by_frame()
    assert sum(len(v) for v in by_frame.values()) == 3355
    stats = viewpoint_depth_stats(frames, sfm_points=by_frame, progress=False)
    assert all(s.source == "sfm_points" and s.median > 0 for s in stats.values())
    doubled = sfm_result_from_model(find_model_dir(scene), frames, scale=2.0, scale_source="given")
    assert np.allclose(doubled.points_xyz, 2.0 * result.points_xyz)


def test_known_per_image_intrinsics_go_into_the_database(tmp_path):
    """Frames with different known intrinsics: one PINHOLE camera each, with the given values."""
    import pycolmap

    from tagmap.frames import Frame
    from tagmap.sfm.extract import set_database_cameras
    from tagmap.viewpoints import Intrinsics

    rng = np.random.default_rng(3)
    ks = {"a.png": Intrinsics(100.0, 101.0, 40.0, 30.0, 80, 60), "b.png": Intrinsics(120.0, 119.0, 41.0, 29.0, 80, 60)}
    for name in ks:
        Image.fromarray(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)).save(tmp_path / name)
    db_path = tmp_path / "db.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    pycolmap.extract_features(
        str(db_path),
        str(tmp_path),
        image_names=list(ks),
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader,
        device=pycolmap.Device.cpu,
    )
    set_database_cameras(db_path, {n: Frame(n, str(tmp_path / n), intrinsics=k) for n, k in ks.items()})
    db = pycolmap.Database.open(str(db_path))
    try:
        for image in db.read_all_images():
            cam = db.read_camera(image.camera_id)
            k = ks[image.name]
            assert cam.model_name == "PINHOLE" and np.allclose(cam.params, [k.fx, k.fy, k.cx, k.cy])
    finally:
        db.close()
