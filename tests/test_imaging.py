"""Image loading: exact pixel round trips, clear errors for missing / corrupt / truncated files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tagmap.depth import default_depth_scale, load_depth_m
from tagmap.errors import InputError
from tagmap.imaging import load_labels, load_rgb
from tagmap.readers.common import image_size


def _photo(h: int = 48, w: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 4 % 256, yy * 5 % 256, (xx + yy) * 3 % 256], axis=2).astype(np.uint8)


def test_load_rgb_png_round_trip(tmp_path):
    rgb = _photo()
    Image.fromarray(rgb).save(tmp_path / "a.png")
    out = load_rgb(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (48, 64, 3)
    np.testing.assert_array_equal(out, rgb)


def test_load_rgb_converts_grey_rgba_and_16bit(tmp_path):
    grey = np.arange(48 * 64, dtype=np.uint8).reshape(48, 64)
    Image.fromarray(grey).save(tmp_path / "g.png")
    out = load_rgb(tmp_path / "g.png")
    assert out.shape == (48, 64, 3)
    np.testing.assert_array_equal(out[:, :, 1], grey)

    rgba = np.dstack([_photo(), np.full((48, 64), 7, np.uint8)])
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(load_rgb(tmp_path / "a.png"), _photo())

    g16 = np.full((4, 5), 65535, np.uint16)
    g16[0, 0] = 0
    Image.fromarray(g16).save(tmp_path / "g16.png")
    out16 = load_rgb(tmp_path / "g16.png")
    assert out16[0, 0, 0] == 0 and out16[1, 1, 2] == 255


def test_truncated_jpeg_is_an_input_error_naming_the_file(tmp_path, sevenscenes):
    data = (sevenscenes / "frames" / "frame-000000.color.jpg").read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) // 2])
    # Image.open alone succeeds on this file: only decoding the pixels reveals the truncation.
    Image.open(cut)
    with pytest.raises(InputError) as err:
        load_rgb(cut)
    msg = str(err.value)
    assert str(cut) in msg and "truncated" in msg and "\n" not in msg
    # The untouched file still loads, with the size the dataset README states.
    full = load_rgb(sevenscenes / "frames" / "frame-000000.color.jpg")
    assert full.shape == (480, 640, 3)


def test_truncated_png_and_garbage_and_missing(tmp_path):
    Image.fromarray(_photo(200, 300)).save(tmp_path / "big.png")
    data = (tmp_path / "big.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InputError, match="cut.png"):
        load_rgb(tmp_path / "cut.png")
    (tmp_path / "junk.jpg").write_bytes(b"this is not an image" * 10)
    with pytest.raises(InputError, match="junk.jpg: not a readable image"):
        load_rgb(tmp_path / "junk.jpg")
    with pytest.raises(InputError, match="nope.png: image not found"):
        load_rgb(tmp_path / "nope.png")


def test_load_depth_uint16_millimetres_to_metres(tmp_path):
    mm = np.array([[0, 1000, 2500], [600, 65535, 1]], dtype=np.uint16)
    Image.fromarray(mm).save(tmp_path / "d.png")
    d = load_depth_m(tmp_path / "d.png", 1000.0)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, mm.astype(np.float64) / 1000.0, rtol=1e-7, atol=1e-6)
    assert d[0, 0] == 0.0  # invalid stays 0
    # TUM-style scale: 5000 units per metre
    np.testing.assert_allclose(load_depth_m(tmp_path / "d.png", 5000.0)[0, 1], 0.2, atol=1e-7)


def test_load_depth_real_7scenes_and_big_endian_pgm(sevenscenes, shared_data):
    d = load_depth_m(sevenscenes / "frames" / "frame-000000.depth.png")
    assert d.shape == (480, 640)
    valid = d[d > 0]
    # README: 0 = invalid on about 4-11 % of pixels; indoor kitchen depths are a few metres.
    assert 0.02 < 1 - valid.size / d.size < 0.15
    assert 0.4 < float(np.median(valid)) < 4.0
    pgm = load_depth_m(shared_data / "nyu_dining_room_slambook2" / "depth" / "1.pgm")
    assert pgm.shape == (480, 640) and 0.5 < float(np.median(pgm[pgm > 0])) < 6.0


def test_load_depth_float_tiff_and_npy_are_metres(tmp_path):
    m = np.array([[0.0, 1.25], [np.nan, -3.0]], dtype=np.float32)
    Image.fromarray(m, mode="F").save(tmp_path / "d.tif")
    # float files are metres: their natural depth scale is 1 (the pipeline's default for them)
    assert default_depth_scale(tmp_path / "d.tif") == 1.0
    d = load_depth_m(tmp_path / "d.tif", default_depth_scale(tmp_path / "d.tif"))
    # NaN and negative depths are invalid, stored as 0 (the one depth loader; the old second one kept NaN)
    assert d[0, 1] == pytest.approx(1.25) and d[1, 0] == 0.0 and d[1, 1] == 0.0
    np.save(tmp_path / "d.npy", np.array([[2.0, np.inf]], np.float64))
    npy = load_depth_m(tmp_path / "d.npy", default_depth_scale(tmp_path / "d.npy"))
    np.testing.assert_array_equal(npy, np.array([[2.0, 0.0]], np.float32))


def test_load_depth_rejects_rgb(tmp_path):
    Image.fromarray(_photo()).save(tmp_path / "rgb.png")
    with pytest.raises(InputError, match="rgb.png: depth map has RGB pixels"):
        load_depth_m(tmp_path / "rgb.png")


def test_load_labels_uint16_round_trip_and_errors(tmp_path):
    ids = np.array([[0, 1, 2], [300, 65535, 7]], dtype=np.uint16)
    Image.fromarray(ids).save(tmp_path / "l.png")
    out = load_labels(tmp_path / "l.png")
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, ids)
    Image.fromarray(ids.astype(np.uint8)).save(tmp_path / "l8.png")
    np.testing.assert_array_equal(load_labels(tmp_path / "l8.png"), ids.astype(np.uint8).astype(np.uint16))
    Image.fromarray(_photo()).save(tmp_path / "rgb.png")
    with pytest.raises(InputError, match="rgb.png: label image has RGB"):
        load_labels(tmp_path / "rgb.png")


def test_image_size_reads_header(tmp_path):
    Image.fromarray(_photo(30, 70)).save(tmp_path / "s.png")
    assert image_size(tmp_path / "s.png") == (70, 30)
