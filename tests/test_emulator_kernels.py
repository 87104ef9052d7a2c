"""The CUDA kernels, run on the emulated device, against the CPU path on real trained assets (the
fuel injection volume, and a smoke-plume sequence at a fractional time): point samples (values and
gradients) and rendered images and depth, across activations, network shapes, accumulation
precisions, gradient methods and render modes.

Why the bounds are what they are. The kernels differ from the CPU evaluator in three places, all
by design: every hidden activation and the encoding are rounded to fp16 (relative 2^-11 ~ 4.9e-4,
compounding over the layers), fp16 accumulation (acc16) rounds every partial sum of the tensor-core
products too, and the latent textures interpolate with 8-bit weights (the CUDA texture unit: up to
1/512 of a texel step per axis) where the CPU uses exact trilinear weights. On these assets that
puts point samples within 4e-3 (acc32) / 1.5e-2 (acc16) of the CPU in the normalised [0, 1] range,
gradients within 3 % of their largest magnitude (ReLU: at 97 % of the samples, its derivative jumps
at 0), images above 40 dB PSNR, and the DVR depth within one ray step (it is where the accumulated
opacity crosses 0.1, so a sample earlier or later moves it by a step).
"""
from __future__ import annotations

import numpy as np
import pytest

from neuvol.core.backends import cuda_emulator
from neuvol.core.backends.cuda_frontend import GpuEvaluator, GpuRenderer
from neuvol.core.render.camera import Camera
from neuvol.core.cli.render import box_centre_and_radius
from neuvol.core import CompressSettings, compress, compress_sequence
from neuvol.core.model.config import NetworkConfig
from neuvol.core.evaluation.evaluator import AssetField, Evaluator
from neuvol.core.render.image_metrics import psnr
from neuvol.core.render.cpu_renderer import RenderSettings, render
from neuvol.core.volume.sequence import read_sequence
from neuvol.core.render.transfer import resolve_tf
from neuvol.core.volume.files import read_volume
from support.requirements import require, require_module

POINT_BOUND = {True: 4e-3, False: 1.5e-2}  # fp32 / fp16 accumulation


@pytest.fixture(scope="module")
def device():
    ok, why = cuda_emulator.emulator_status()
    require(ok, why)
    return cuda_emulator.EmulatedDevice(seed=1)


_ASSETS: dict = {}


def trained(shared_data, channels=32, layers=3, activation="snakealt"):
    """A fuel asset briefly trained with this network (cached for the module)."""
    require_module("torch")
    key = (channels, layers, activation)
    if key not in _ASSETS:
        volume = read_volume(shared_data / "volumes" / "fuel_64x33x32_uint8.raw")
        net = NetworkConfig(channels=channels, hidden_layers=layers, activation=activation)
        # A budget the wide networks fit in (these assets test the kernels, not compression).
        budget = 40_000 if channels * layers <= 128 else 160_000
        # A fixed number of epochs, not a time limit: the same asset however busy the machine is.
        # Deep networks start slower: at 8 epochs the 6-layer one still renders almost empty.
        epochs = 8 if layers <= 4 else 16
        # The deep one trains plain 8-bit grids: in 16 epochs its rate-trained grid still renders
        # empty (the others are rate-trained, as compress makes them by default).
        bits = "auto" if layers <= 4 else "plain"
        result = compress(volume, CompressSettings(max_bytes=budget, network=net, epochs=epochs, threads=2, seed=1,
                                                   latent_bits=bits))
        _ASSETS[key] = result.asset
    return _ASSETS[key]


@pytest.fixture(scope="module")
def plume(shared_data):
    require_module("torch")
    seq = read_sequence(shared_data / "sequences" / "smoke_plume" / "vdb" / "smoke_####_64x96x64.vdb",
                        frames=[20, 21, 22])
    return compress_sequence(seq, CompressSettings(ratio=20, epochs=6, threads=2, keyframe_every=2, seed=1)).asset


def points(n=600, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.random((n, 3)).astype(np.float32)
    u[:20] = np.clip(u[:20], 0.0, 1.0).round()  # corners: the clamped texture borders
    return u


def camera_for(asset, width=40, height=28, yaw=30.0):
    centre, radius = box_centre_and_radius(asset.normalised_to_world())
    return Camera.orbit(yaw, 20.0, 3.0 * radius, 40.0, width, height, target=centre)


def compare_render(device, asset, time=None, fp32_accum=True, size=(40, 28), **settings):
    cam = camera_for(asset, *size)
    tf = resolve_tf("fire")
    box = asset.normalised_to_world()
    gpu = GpuRenderer(asset, device, fp32_accum).render(cam, tf, RenderSettings(**settings), box, time)
    ref = render(AssetField(asset, time), cam, tf, RenderSettings(**settings), box)
    assert ref.rgba[..., 3].max() > 0.3, "the view must show the volume"
    quality = psnr(ref.rgba, gpu.rgba)
    assert quality >= 40.0, f"{settings}: {quality:.1f} dB"
    # DVR depth is where the opacity reaches depth_threshold: a pixel whose whole opacity ends
    # within rounding of it (measured: 0.09999 against 0.10011) may reach it in one only, or
    # far along the ray in one, where its opacity creeps past the threshold.
    rs = RenderSettings(**settings)
    grazing = (np.abs(ref.rgba[..., 3] - rs.depth_threshold) <= 2e-3) if rs.mode == "dvr" else np.zeros_like(ref.depth, bool)
    assert grazing.mean() < 0.02
    assert np.array_equal(np.isinf(ref.depth)[~grazing], np.isinf(gpu.depth)[~grazing]), \
        "the same pixels reach the depth threshold"
    hit = np.isfinite(ref.depth) & ~grazing
    step = RenderSettings(**settings).step * float(np.linalg.norm(box[:3, :3], axis=0).max()) / min(asset.dims)
    miss = np.abs(gpu.depth[hit] - ref.depth[hit])
    # A sample whose value sits within rounding of the threshold (DVR opacity, iso value) is taken
    # one step earlier or later; elsewhere iso's bisection agrees far below a step. A ray whose
    # opacity (DVR) or field (iso) runs along the threshold for many steps crosses it far apart in
    # the two (measured on the snake asset: one pixel of 184, 7.4 steps; one of 139 in iso): at
    # most 1 % of the pixels.
    far = miss > 1.01 * step
    assert far.sum() <= 0.01 * hit.sum(), f"{far.sum()} of {hit.sum()} pixels more than a step apart"
    if settings.get("mode") == "iso":
        assert np.median(miss) <= 0.05 * step
    return quality


# ------------------------------------------------------------------------------ samples


@pytest.mark.parametrize("fp32_accum", [True, False], ids=["acc32", "acc16"])
def test_point_samples_match_the_cpu(shared_data, device, fp32_accum):
    asset = trained(shared_data)
    u = points()
    gpu = GpuEvaluator(asset, device, fp32_accum).sample(u)
    cpu = Evaluator(asset).sample(u)
    assert np.abs(gpu - cpu).max() <= POINT_BOUND[fp32_accum]
    assert np.abs(gpu - cpu).mean() <= POINT_BOUND[fp32_accum] / 8


@pytest.mark.parametrize("method", ["adjoint", "fd"])
def test_gradients_match_the_cpu(shared_data, device, method):
    asset = trained(shared_data)
    u = points(300, seed=1)
    value, grad = GpuEvaluator(asset, device).sample_with_gradient(u, method=method)
    cpu = Evaluator(asset)
    if method == "adjoint":
        ref_value, ref_grad = cpu.sample_with_gradient(u)  # the unclamped network's gradient
        ref_value = np.clip(ref_value, 0, 1)
    else:
        ref_value, ref_grad = AssetField(asset).sample_with_gradient(u, method="fd")
    assert np.abs(value - ref_value).max() <= POINT_BOUND[True]
    scale = np.abs(ref_grad).max()
    assert np.abs(grad - ref_grad).max() <= 0.03 * scale, f"{method}: {np.abs(grad - ref_grad).max()} of {scale}"


@pytest.mark.parametrize("shape", [("snake", 32, 3), ("sine", 32, 3), ("relu", 32, 3), ("snakealt", 32, 4),
                                   pytest.param(("snakealt", 48, 6), marks=pytest.mark.slow),  # 20 s each:
                                   pytest.param(("snakealt", 128, 2), marks=pytest.mark.slow)],  # training
                         ids=lambda s: f"{s[0]}-{s[1]}x{s[2]}")
def test_every_activation_and_shape_samples_like_the_cpu(shared_data, device, shape):
    activation, channels, layers = shape
    asset = trained(shared_data, channels, layers, activation)
    u = points(200, seed=2)
    value, grad = GpuEvaluator(asset, device).sample_with_gradient(u, method="adjoint")
    ref_value, ref_grad = Evaluator(asset).sample_with_gradient(u)
    assert np.abs(value - np.clip(ref_value, 0, 1)).max() <= POINT_BOUND[True]
    err = np.abs(grad - ref_grad).max(axis=1) / np.abs(ref_grad).max()
    if activation == "relu":
        # ReLU's derivative jumps at 0: a pre-activation within fp16 rounding of 0 takes the other
        # side on the GPU, so a few samples' gradients differ by a whole unit's contribution.
        assert (err <= 0.03).mean() >= 0.97 and np.median(err) <= 2e-3
    else:
        assert err.max() <= 0.03


def test_a_sequence_at_a_fractional_time(plume, device):
    """Two keyframes' textures, each fetched with 8-bit weights, are mixed: half as much again."""
    u = points(400, seed=3)
    for time in (20.0, 21.5, 22.0):
        gpu = GpuEvaluator(plume, device).sample(u, time)
        cpu = Evaluator(plume).sample(u, time)
        assert np.abs(gpu - cpu).max() <= 1.5 * POINT_BOUND[True], time


# ------------------------------------------------------------------------------ images


@pytest.mark.parametrize("settings", [
    {},
    {"empty_space_skipping": False},
    {"shading": True, "gradient_method": "fd"},
    {"shading": True, "gradient_method": "adjoint"},
    {"mode": "iso", "iso_value": 0.3, "gradient_method": "fd"},
    {"mode": "iso", "iso_value": 0.3, "gradient_method": "adjoint"},
], ids=["dvr", "dvr-noskip", "dvr-shaded-fd", "dvr-shaded-adjoint", "iso-fd", "iso-adjoint"])
def test_images_match_the_cpu_renderer(shared_data, device, settings):
    compare_render(device, trained(shared_data), **settings)


def test_fp16_accumulation_images(shared_data, device):
    compare_render(device, trained(shared_data), fp32_accum=False, shading=True, gradient_method="adjoint")


@pytest.mark.slow  # a minute: the 128-wide network on the emulated device (its samples are checked by default)
def test_wide_network_image(shared_data, device):
    compare_render(device, trained(shared_data, 128, 2), size=(24, 16), shading=True, gradient_method="adjoint")


def test_sequence_image_between_keyframes(plume, device):
    compare_render(device, plume, time=21.5, shading=True, gradient_method="fd")


@pytest.mark.slow
@pytest.mark.parametrize("fp32_accum", [True, False], ids=["acc32", "acc16"])
@pytest.mark.parametrize("shape", [("snakealt", 32, 3), ("snake", 32, 3), ("sine", 32, 3), ("relu", 32, 3),
                                   ("snakealt", 32, 4), ("snakealt", 48, 6), ("snakealt", 128, 2)],
                         ids=lambda s: f"{s[0]}-{s[1]}x{s[2]}")
def test_the_whole_matrix(shared_data, device, shape, fp32_accum):
    """Every shape and activation with both accumulations: samples with each gradient method,
    a shaded DVR image and an iso image."""
    activation, channels, layers = shape
    asset = trained(shared_data, channels, layers, activation)
    u = points(200, seed=4)
    cpu = Evaluator(asset).sample(u)
    gpu = GpuEvaluator(asset, device, fp32_accum)
    assert np.abs(gpu.sample(u) - cpu).max() <= POINT_BOUND[fp32_accum]
    for method in ("fd", "adjoint"):
        value, _ = gpu.sample_with_gradient(u, method=method)
        assert np.abs(value - cpu).max() <= POINT_BOUND[fp32_accum]
    compare_render(device, asset, fp32_accum=fp32_accum, shading=True, gradient_method="adjoint")
    compare_render(device, asset, fp32_accum=fp32_accum, mode="iso", iso_value=0.3, gradient_method="fd")
