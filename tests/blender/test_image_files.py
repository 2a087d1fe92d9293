"""Image files the right way up, checked with readers and writers that are not ours."""
import numpy as np

import bpy
from densebody_addon.blender import images
from tests.png_reader import read_png, write_png


def _asymmetric(rng, h=9, w=13):
    rgb = rng.integers(0, 256, size=(h, w, 3)) / 255.0
    rgb[1, 10] = (1.0, 0.0, 0.0)          # a marker near the top right
    return rgb.astype(np.float32)


def test_png_files_hold_row_0_at_the_top(rng, tmp_path):
    rgb = _asymmetric(rng)
    images.save_image(tmp_path / "a.png", rgb, 8)
    pixels, depth = read_png(tmp_path / "a.png")
    assert depth == 8 and pixels.shape == (9, 13, 3)
    np.testing.assert_array_equal(pixels, np.rint(rgb * 255).astype(np.uint8))
    assert tuple(pixels[1, 10]) == (255, 0, 0)
    images.save_image(tmp_path / "b.png", rgb, 16)
    pixels, depth = read_png(tmp_path / "b.png")
    assert depth == 16
    np.testing.assert_array_equal(pixels, np.rint(rgb.astype(np.float64) * 65535).astype(np.uint16))


def test_reading_a_png_written_by_hand(rng, tmp_path):
    want = rng.integers(0, 256, size=(7, 11, 3)).astype(np.uint8)
    write_png(tmp_path / "hand.png", want)
    got = images.load_image(tmp_path / "hand.png")
    np.testing.assert_array_equal(np.rint(got * 255).astype(np.uint8), want)


def test_exr_rows_as_blender_stores_them(rng, tmp_path):
    """Blender keeps pixel rows bottom-up: the file's top row is the buffer's last."""
    rgb = _asymmetric(rng) * 100 - 20
    images.save_image(tmp_path / "a.exr", rgb)
    img = bpy.data.images.load(str(tmp_path / "a.exr"))
    w, h = img.size
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    buffer = px.reshape(h, w, img.channels)[:, :, :3]
    np.testing.assert_allclose(buffer[h - 1 - 1, 10], rgb[1, 10], rtol=1e-6)
    np.testing.assert_allclose(buffer[::-1], rgb, rtol=1e-6, atol=1e-5)
