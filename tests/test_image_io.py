import numpy as np
import pytest

from neuvol.core.errors import NeuvolError
from neuvol.core.render.image_files import load_exr, load_png, save_exr, save_image, save_png, srgb_decode, srgb_encode
from neuvol.core.render.image_metrics import psnr, ssim


def premultiplied(rng, h=12, w=9):
    a = rng.random((h, w, 1)).astype(np.float32)
    a[0, 0] = 0.0
    return np.concatenate([rng.random((h, w, 3)).astype(np.float32) * a, a], axis=-1)


def test_exr_round_trip_is_exact_with_depth(tmp_path):
    rng = np.random.default_rng(0)
    rgba = premultiplied(rng)
    rgba[1, 1, :3] = 3.5  # HDR values survive
    depth = rng.random(rgba.shape[:2]).astype(np.float32)
    depth[2, 3] = np.inf
    path = tmp_path / "out.exr"
    save_exr(path, rgba, depth)
    back, z = load_exr(path)
    assert np.array_equal(back, rgba) and np.array_equal(z, depth)
    save_exr(path, rgba)  # overwrite in place, no depth
    assert load_exr(path)[1] is None
    assert [p.name for p in tmp_path.iterdir()] == ["out.exr"]


def test_png_round_trip_within_8_bit_quantisation(tmp_path):
    rng = np.random.default_rng(1)
    rgba = premultiplied(rng)
    rgba[..., 3] = np.maximum(rgba[..., 3], 0.5)  # low alpha amplifies colour quantisation
    rgba[0, 0] = 0
    path = tmp_path / "out.png"
    save_png(path, rgba)
    back = load_png(path)
    assert np.abs(back[..., 3] - rgba[..., 3]).max() <= 0.5 / 255 + 1e-6
    # one 8-bit sRGB step is at most ~1/255 * 2.4 in linear units near 1; alpha scales it
    assert np.abs(back - rgba).max() < 0.02
    assert np.array_equal(back[0, 0], np.zeros(4))


def test_srgb_curve_matches_the_standard():
    x = np.array([0.0, 0.0031308, 0.5, 1.0])
    assert srgb_encode(x) == pytest.approx([0.0, 0.04045, 0.735357, 1.0], abs=1e-5)
    assert srgb_decode(srgb_encode(x)) == pytest.approx(x, abs=1e-9)


def test_save_image_picks_by_extension_and_rejects_others(tmp_path):
    rgba = premultiplied(np.random.default_rng(2))
    save_image(tmp_path / "a.png", rgba)
    save_image(tmp_path / "a.exr", rgba, np.zeros(rgba.shape[:2], np.float32))
    assert load_exr(tmp_path / "a.exr")[1] is not None
    with pytest.raises(NeuvolError, match="exr or .png"):
        save_image(tmp_path / "a.tif", rgba)
    with pytest.raises(NeuvolError, match="does not exist"):
        save_image(tmp_path / "missing" / "a.png", rgba)


def test_metrics_identical_and_perturbed_images():
    rng = np.random.default_rng(3)
    a = premultiplied(rng, 32, 32)
    assert psnr(a, a) == np.inf and ssim(a, a) == pytest.approx(1.0)
    b = a.copy()
    b[..., :3] += 0.01
    assert psnr(a, b) == pytest.approx(40.0, abs=0.2)  # RMSE 0.01 over data range 1
    assert ssim(a, b) < 1.0
