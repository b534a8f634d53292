"""Files (EXR, PNG, .npy, sRGB) and the built-in scenes."""

import math

import numpy as np
import pytest

from vrr_jax import io
from vrr_jax.scenes import SNELLEN_ROWS, eye_chart, load_scene, motorcycle, room


def test_srgb_transfer_function():
    assert float(io.linear_to_srgb(np.array(0.5))) == pytest.approx(0.735357, abs=1e-6)
    assert float(io.srgb_to_linear(np.array(0.5))) == pytest.approx(0.214041, abs=1e-6)
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(io.srgb_to_linear(io.linear_to_srgb(x)), x, atol=1e-12)
    assert float(io.srgb_to_linear(np.array(0.04045))) == pytest.approx(0.04045 / 12.92)


def test_exr_roundtrip_with_depth_and_blender_names(tmp_path):
    import OpenEXR

    rng = np.random.default_rng(0)
    img = rng.uniform(0, 4, (12, 16, 3))  # linear HDR values survive
    depth = rng.uniform(0.3, 9, (12, 16))
    depth[0, 0] = np.inf
    path = io.write_exr(tmp_path / "a.exr", img, depth)
    back_img, back_depth = io.read_rgbd(path)
    np.testing.assert_allclose(back_img, img.astype(np.float32), rtol=1e-6)
    np.testing.assert_allclose(back_depth, depth.astype(np.float32), rtol=1e-6)
    blender = {"ViewLayer.Combined.R": img[..., 0].astype(np.float32), "ViewLayer.Combined.G": img[..., 1].astype(np.float32),
               "ViewLayer.Combined.B": img[..., 2].astype(np.float32), "ViewLayer.Depth.Z": depth.astype(np.float32)}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, blender) as f:
        f.write(str(tmp_path / "b.exr"))
    b_img, b_depth = io.read_rgbd(tmp_path / "b.exr")
    np.testing.assert_allclose(b_depth, depth.astype(np.float32), rtol=1e-6)
    io.write_exr(tmp_path / "nodepth.exr", img)
    with pytest.raises(ValueError, match="no depth channel"):
        io.read_rgbd(tmp_path / "nodepth.exr")


def test_png_is_srgb_encoded_and_decoded(tmp_path):
    img = np.linspace(0, 1, 64 * 3).reshape(8, 8, 3)
    for bits, tol, ext in ((8, 5e-3, "png"), (16, 2e-5, "tif")):  # an 8-bit sRGB step: up to 0.0047 linear
        path = io.write_png(tmp_path / f"x{bits}.{ext}", img, bits=bits)
        np.testing.assert_allclose(io.read_image(path), img, atol=tol)
    raw = __import__("skimage.io").io.imread(tmp_path / "x8.png")
    assert raw[4, 0, 0] == round(255 * float(io.linear_to_srgb(np.array(img[4, 0, 0]))))


def test_depth_files_and_their_errors(tmp_path):
    d = np.full((6, 7), 2.0)
    np.save(tmp_path / "d.npy", d)
    np.testing.assert_allclose(io.read_depth(tmp_path / "d.npy"), d)
    import skimage.io

    skimage.io.imsave(tmp_path / "d.png", np.full((6, 7), 2000, np.uint16), check_contrast=False)
    np.testing.assert_allclose(io.read_depth(tmp_path / "d.png", scale_m=1e-3), d)
    with pytest.raises(ValueError, match="scale_m"):
        io.read_depth(tmp_path / "d.png")
    np.save(tmp_path / "nan.npy", np.where(np.eye(6, 7) > 0, np.nan, 1.0))
    with pytest.raises(ValueError, match="NaN"):
        io.read_depth(tmp_path / "nan.npy")
    np.save(tmp_path / "neg.npy", -d)
    with pytest.raises(ValueError, match="positive"):
        io.read_depth(tmp_path / "neg.npy")
    io.write_png(tmp_path / "img.png", np.ones((5, 7, 3)) * 0.5)
    with pytest.raises(ValueError, match="differ in size"):
        io.read_rgbd(tmp_path / "img.png", tmp_path / "d.npy")
    with pytest.raises(ValueError, match="only EXR"):
        io.read_rgbd(tmp_path / "img.png")


def test_eye_chart_letters_have_snellen_sizes():
    chart = eye_chart(pixel_arcmin=1.0, distance_m=6.0, letters=3)
    img, depth = chart.flatten()
    assert np.all(depth == 6.0)
    ink = img[..., 0] < 0.5
    rows = np.flatnonzero(ink.any(axis=1))
    runs = np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1)
    heights = [len(r) for r in runs]
    assert heights == [round(5 * x / 20) for x in SNELLEN_ROWS]  # 20/20 → 5 px = 5 arcmin
    assert chart.pixel_arcmin == pytest.approx(1.0)


def test_room_and_motorcycle_scenes():
    scene = room(shape=(60, 80))
    img, depth = scene.flatten()
    assert img.shape == (60, 80, 3) and set(np.unique(depth)) == {0.5, 1.5, 4.0}
    assert 0 <= img.min() and img.max() <= 1
    image, depth_m, fov = motorcycle(near_m=0.5)
    assert image.shape == (500, 741, 3) and depth_m.shape == (500, 741)
    assert np.all(np.isfinite(depth_m)) and depth_m.min() == pytest.approx(0.5)
    assert 2.0 < depth_m.max() / depth_m.min() < 10.0  # metric depths ≈ 1.9–6 m, ratios kept
    assert fov == pytest.approx(math.degrees(2 * math.atan(741 / 2 / 994.978)))
    with pytest.raises(ValueError, match="unknown scene"):
        load_scene("beach")
