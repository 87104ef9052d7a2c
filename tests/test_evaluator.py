"""The numba evaluator against the PyTorch model it must reproduce, forward and adjoint."""
import numpy as np
import pytest
import torch

from neuvol.core.asset.format import Asset
from neuvol.core.pipeline.compress import build_asset
from neuvol.core.model.config import NetworkConfig
from neuvol.core.evaluation.evaluator import AssetField, Evaluator, decode, voxel_centres
from neuvol.core.model.torch_fvsrn import FVSRN
from neuvol.core.volume.volume import Volume


def torch_twin(cfg: NetworkConfig, seed: int = 0, keyframes: int = 1):
    """A random torch model and the asset built from it, with the torch weights snapped to the
    stored precision so both compute the same function."""
    torch.manual_seed(seed)
    model = FVSRN(cfg, keyframes)
    with torch.no_grad():
        model.latent.mul_(10.0)  # a latent grid that matters as much as after training
        for layer in model.layers:
            layer.weight.copy_(layer.weight.half().float())
            layer.bias.uniform_(-0.5, 0.5)
            layer.bias.copy_(layer.bias.half().float())
    asset = build_asset(model, cfg, Volume(np.zeros((2, 2, 2), np.uint8)), (0.0, 1.0), {})
    if cfg.latent_features:
        with torch.no_grad():
            deq = np.stack([g.dequantised().reshape(cfg.latent_features, -1).T for g in asset.grids])
            model.latent.copy_(torch.from_numpy(deq))
    return model, asset


def positions(n=3000, seed=1):
    u = np.random.default_rng(seed).random((n, 3)).astype(np.float32)
    # borders and corners, where clamping matters
    u[:8] = [[0, 0, 0], [1, 1, 1], [0, 1, 0.5], [1, 0, 0.25], [0.001, 0.999, 0.5], [0.5, 0.5, 0.5],
             [0.02, 0.5, 0.98], [1, 1, 0]]
    return u


CONFIGS = [
    NetworkConfig(latent_res=(6, 7, 5)),
    NetworkConfig(channels=48, hidden_layers=2, latent_res=(3, 4, 5), activation="snake"),
    NetworkConfig(channels=16, hidden_layers=4, latent_features=32, latent_res=(4, 4, 4), activation="sine"),
    NetworkConfig(latent_features=0, activation="relu"),
]


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.hidden_layers}x{c.channels}-F{c.latent_features}-{c.activation}")
def test_forward_matches_torch(cfg):
    model, asset = torch_twin(cfg)
    u = positions()
    ref = model(torch.from_numpy(u)).detach().numpy()
    out = Evaluator(asset).sample_raw(u)
    assert np.abs(ref).max() > 0.1  # a non-trivial function
    np.testing.assert_allclose(out, ref, atol=2e-4 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("cfg", CONFIGS[:3], ids=lambda c: f"{c.hidden_layers}x{c.channels}-{c.activation}")
def test_adjoint_matches_autograd(cfg):
    model, asset = torch_twin(cfg, seed=3)
    # stay off the latent texel-centre lines where the trilinear derivative jumps
    u = np.random.default_rng(2).uniform(0.1, 0.9, (500, 3)).astype(np.float32)
    ut = torch.from_numpy(u).requires_grad_(True)
    model(ut).sum().backward()
    _, grad = Evaluator(asset).sample_with_gradient(u)
    scale = np.abs(ut.grad.numpy()).max()
    np.testing.assert_allclose(grad, ut.grad.numpy(), atol=1e-3 * scale)


def test_field_gradient_methods_agree():
    model, asset = torch_twin(NetworkConfig(latent_res=(4, 4, 4)), seed=5)
    # a gentle field inside (0, 1), so clamping does not flatten the finite differences
    asset.weights[-1] = (asset.weights[-1].astype(np.float32) * 0.01).astype(np.float16)
    asset.biases[-1] = np.array([0.5], np.float16)
    asset.dims = (256, 256, 256)
    field = AssetField(asset)
    u = np.random.default_rng(4).uniform(0.2, 0.8, (400, 3)).astype(np.float32)
    v1, g_fd = field.sample_with_gradient(u, "fd")
    v2, g_adj = field.sample_with_gradient(u, "adjoint")
    np.testing.assert_allclose(v1, v2, atol=1e-6)
    # one-voxel central differences smooth the field: compare direction and size loosely
    cos = np.sum(g_fd * g_adj, 1) / (np.linalg.norm(g_fd, axis=1) * np.linalg.norm(g_adj, axis=1) + 1e-12)
    assert np.median(cos) > 0.95


def test_decode_returns_source_units_at_voxel_centres():
    model, asset = torch_twin(NetworkConfig(latent_res=(4, 4, 4)))
    asset.value_range = (-100.0, 300.0)
    asset.dims = (7, 5, 3)
    out = decode(asset)
    assert out.shape == (3, 5, 7) and out.dtype == np.float32
    u = voxel_centres((7, 5, 3))
    np.testing.assert_allclose(u[1], [1.5 / 7, 0.5 / 5, 0.5 / 3], rtol=1e-6)  # x fastest
    expected = np.clip(Evaluator(asset).sample_raw(u), 0, 1) * 400 - 100
    np.testing.assert_allclose(out.ravel(), expected, atol=1e-3)
    assert decode(asset, (14, 10, 6)).shape == (6, 10, 14)


def test_time_interpolation_between_keyframes():
    cfg = NetworkConfig(latent_res=(4, 4, 4), time_encoding="latent")
    model, asset = torch_twin(cfg, keyframes=3)
    asset.keyframes = [0.0, 10.0, 30.0]
    ev = Evaluator(asset)
    u = positions(200)
    # exactly at a keyframe: that keyframe's grid alone
    only = [Asset(cfg, asset.weights, asset.biases, [g], [0.0], (0, 1), (4, 4, 4)) for g in asset.grids]
    for t, single in zip(asset.keyframes, only):
        np.testing.assert_allclose(ev.sample_raw(u, t), Evaluator(single).sample_raw(u), atol=1e-5)
    # halfway: the network sees the average of both latent grids
    key = torch.zeros(200, dtype=torch.long) + 1
    mid = model(torch.from_numpy(u), key=key, wkey=torch.full((200,), 0.25)).detach().numpy()
    np.testing.assert_allclose(ev.sample_raw(u, 15.0), mid, atol=2e-4)


def test_fourier_features_are_exact_at_every_octave():
    """The 2x128 network's features reach 2^20 cycles per box: the CPU evaluator and the trainer
    must both give sin(2π 2^j p) accurately there (the kernels use sincospif), not noise."""
    cfg = NetworkConfig(channels=128, hidden_layers=2, latent_features=0)
    m = cfg.fourier_features
    u = positions(500)
    ev = Evaluator(torch_twin(cfg)[1])
    h = ev.encode(u)
    axes, octave = np.arange(m) % 3, np.arange(m) // 3
    angle = 2 * np.pi * (2.0 ** octave)[None, :] * u.astype(np.float64)[:, axes]
    want = np.concatenate([np.sin(angle), np.cos(angle)], axis=1)
    assert np.abs(h[:, 4:4 + 2 * m] - want).max() < 2e-6
    model = FVSRN(cfg)
    trained = model.encode(torch.from_numpy(u))[:, 4:4 + 2 * m].numpy()
    assert np.abs(trained - want).max() < 2e-6


def test_the_evaluator_needs_only_numpy_and_numba(tmp_path):
    """What Blender's Python has: decoding an asset works with neither torch nor SciPy
    importable (the layer products are numba's own SIMD kernel, not BLAS through SciPy)."""
    import subprocess
    import sys

    cfg = NetworkConfig(channels=16, hidden_layers=2, latent_features=16, latent_res=(4, 4, 4))
    _, asset = torch_twin(cfg)
    from neuvol.core.asset.format import save_asset

    path = tmp_path / "a.nvol"
    save_asset(asset, path)
    # None in sys.modules makes any import of them fail, as in Blender where they are not installed.
    code = ("import sys; sys.modules['torch'] = sys.modules['scipy'] = None;"
            "from neuvol.core.asset.format import load_asset; from neuvol.core.evaluation.evaluator import decode;"
            f"v = decode(load_asset({str(path)!r}), (8, 8, 8)); print(v.shape)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and "(8, 8, 8)" in run.stdout, run.stderr[-2000:]
