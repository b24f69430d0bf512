"""The ScanNet (mmdet3d) reader, its axis alignment of image poses, the splat surface and the
simulated views, on the real scene0000_00 sample."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tagmap.errors import InputError
from tagmap.evaluation.scannet import read_mmdet3d, resolve_prefix


@pytest.fixture(scope="module")
def scannet_dir(shared_data):
    return shared_data / "scannet_scene0000_00_mmdet3d"


@pytest.fixture(scope="module")
def scene(scannet_dir):
    return read_mmdet3d(scannet_dir / "instance_data" / "scene0000_00")


def colour_correlation(scene, image_path, T_world_cam) -> float:
    """Pearson r between vertex grey values and the image's grey values where they project
    (no occlusion handling, as the dataset README measures it)."""
    img = np.asarray(Image.open(image_path).convert("L"), dtype=np.float64)
    K = scene.intrinsics
    T_cam_world = np.linalg.inv(T_world_cam)
    p = scene.vertices @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    front = p[:, 2] > 0.3
    u = K.fx * p[front, 0] / p[front, 2] + K.cx
    v = K.fy * p[front, 1] / p[front, 2] + K.cy
    inside = (u >= 0) & (u < K.width - 1) & (v >= 0) & (v < K.height - 1)
    if inside.sum() < 1000:
        return 0.0
    grey_vertex = scene.colors[front][inside].astype(np.float64).mean(axis=1)
    grey_image = img[v[inside].astype(int), u[inside].astype(int)]
    return float(np.corrcoef(grey_vertex, grey_image)[0, 1])


def test_reader_shapes_and_names(scene):
    assert scene.scene_id == "scene0000_00"
    assert scene.vertices.shape == (81369, 3) and len(scene.semantic) == 81369
    assert scene.boxes.shape == (27, 6)
    assert sorted(set(scene.box_names)) == sorted(
        {
            "window",
            "table",
            "counter",
            "curtain",
            "desk",
            "cabinet",
            "sink",
            "garbagebin",
            "sofa",
            "refrigerator",
            "toilet",
            "bed",
            "door",
        }
    )
    assert scene.box_names.count("cabinet") == 7
    assert scene.intrinsics.width == 1296 and scene.intrinsics.height == 968
    assert len(scene.images) == 3


def test_axis_align_matrix_is_applied_to_image_poses(scene):
    A = scene.axis_align_matrix
    assert A is not None and not np.allclose(A, np.eye(4))
    for im in scene.images:
        np.testing.assert_allclose(im.T_world_cam, A @ im.T_world_cam_original)
        aligned = colour_correlation(scene, im.path, im.T_world_cam)
        original = colour_correlation(scene, im.path, im.T_world_cam_original)
        # the aligned pose sees the vertices where the photo shows them; the stored pose does not
        assert aligned > 0.35, (im.path.name, aligned)
        assert aligned > original + 0.25, (im.path.name, aligned, original)


def test_boxes_are_in_the_vertex_frame(scene):
    fridge = scene.boxes[scene.box_names.index("refrigerator")]
    pts = scene.vertices[scene.semantic == 24]  # nyu40 refridgerator
    inside = np.all((pts >= fridge[:3] - 0.05) & (pts <= fridge[3:] + 0.05), axis=1)
    assert inside.mean() > 0.9


def test_pickle_metadata_gives_the_same_poses(scene, scannet_dir, tmp_path):
    """Without the annotations JSON the reader takes mmdet3d's info pickle (numpy-only unpickler)."""
    inst = tmp_path / "instance_data"
    inst.mkdir()
    for f in (scannet_dir / "instance_data").iterdir():
        (inst / f.name).symlink_to(f)
    (tmp_path / "scannet_infos.pkl").symlink_to(scannet_dir / "scannet_infos.pkl")
    (tmp_path / "posed_images").symlink_to(scannet_dir / "posed_images")
    other = read_mmdet3d(tmp_path)  # a folder holding one scene's instance data
    assert [im.path.name for im in other.images] == [im.path.name for im in scene.images]
    for a, b in zip(other.images, scene.images):
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-6)
    assert other.box_names == scene.box_names


def test_bad_prefix_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="vert_all"):
        resolve_prefix(tmp_path / "nothing")


def test_surface_normals_face_free_space_and_render_matches_photo(scene):
    surf = scene.surface
    floor = scene.semantic == 2
    assert (surf.normals[floor, 2] > 0).mean() > 0.9  # floor faces up
    assert surf.seen.mean() > 0.8
    from tagmap.evaluation.simulate import SplatRenderer

    im = scene.images[0]
    intr = scene.intrinsics.scaled(324, 242)
    rgb, depth, labels = SplatRenderer(scene, intr).render(im.T_world_cam)
    photo = np.asarray(Image.open(im.path).convert("L").resize((324, 242), Image.BILINEAR), dtype=np.float64)
    valid = depth > 0
    assert valid.mean() > 0.9 and (labels > 0).mean() > 0.5
    r = np.corrcoef(rgb.mean(axis=2)[valid], photo[valid])[0, 1]
    assert r > 0.5  # the z-buffered vertex colours look like the photo


def test_simulate_views_writes_a_scene_folder_the_labels_tagger_reads(scene, scannet_dir, tmp_path):
    from tagmap.evaluation.ground_truth import load_ground_truth
    from tagmap.evaluation.simulate import simulate_views
    from tagmap.scenes.scene_folder import load_labels, read_scene_folder
    from tagmap.taggers.base import TaggerInput
    from tagmap.taggers.labels import LabelsTagger

    out = simulate_views(scene, tmp_path / "sim", spacing_m=2.5, n_yaws=2, scale=0.1, write_mesh=False, progress=False)
    sf = read_scene_folder(out, require_instances=True)
    assert any(f.frame_id.startswith("real_") for f in sf.frames)
    assert {i.class_name for i in sf.instances} >= {"refrigerator", "bed", "toilet", "wall", "floor"}
    tagger = LabelsTagger(instances=out / "instances.json")
    tags = set()
    for f in sf.frames:
        tags |= {
            t
            for t, _ in tagger.tag_batch(
                [TaggerInput(np.zeros((1, 1, 3), np.uint8), load_labels(f), str(f.image_path))]
            )[0]
        }
    assert "floor" in tags and len(tags) >= 5
    from tagmap.ingest import ingest_scene

    ingest_scene(out, progress=False)  # the pipeline's ingest accepts the folder (every frame has depth)
    gt = load_ground_truth(out)  # scene.json points back at the mmdet3d boxes
    assert gt.source.startswith("mmdet3d:") and len(gt.of_kind("objects")) == 27
