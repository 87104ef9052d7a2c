"""The CPU trainer's fused step against PyTorch autograd of the same model: every activation and
shape, single volumes and keyframed sequences, every source dtype the working set keeps, any
thread count; the same gradients every time; and training with it as good as with autograd."""
import numpy as np
import pytest
import torch

from neuvol.core.train import trainer
from neuvol.core.model.config import NetworkConfig
from neuvol.core.train.cpu_step import FusedStep
from neuvol.core.model.torch_fvsrn import FVSRN
from neuvol.core.train.settings import TrainSettings
from neuvol.core.train.trainer import reference_at, train

CONFIGS = [
    NetworkConfig(latent_res=(6, 7, 5)),
    NetworkConfig(channels=48, hidden_layers=6, latent_res=(5, 4, 6), activation="snake"),
    NetworkConfig(channels=16, hidden_layers=2, latent_features=32, latent_res=(4, 4, 4), activation="sine"),
    NetworkConfig(channels=32, hidden_layers=1, latent_features=0, activation="relu"),
]
DTYPES = [np.uint8, np.int16, np.float16, np.float32]


def _volume(dtype, frames=1, shape=(13, 11, 9), seed=0) -> tuple[torch.Tensor, tuple[float, float]]:
    rng = np.random.default_rng(seed)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        data = rng.integers(max(info.min, -3000), min(info.max, 3000), (frames, *shape)).astype(dtype)
    else:
        data = (rng.random((frames, *shape)) * 4 - 1).astype(dtype)
    return torch.from_numpy(data), (float(data.min()), float(data.max()))


def _model(cfg, keyframes=1, seed=0) -> FVSRN:
    torch.manual_seed(seed)
    model = FVSRN(cfg, keyframes)
    with torch.no_grad():
        model.latent.mul_(10.0)  # a latent grid that matters as much as after training
        for layer in model.layers:
            layer.bias.uniform_(-0.5, 0.5)
    return model


def _positions(n, seed=1) -> torch.Tensor:
    u = torch.from_numpy(np.random.default_rng(seed).random((n, 3)).astype(np.float32))
    u[:6] = torch.tensor([[0, 0, 0], [1, 1, 1], [0, 1, 0.5], [1, 0, 0.25], [0.001, 0.999, 0.5], [0.5, 0.5, 1]])
    return u


def _autograd(model, vol, value_range, loss, u, frame=None, key=None, wkey=None, tn=None):
    model.zero_grad(set_to_none=True)
    ref = reference_at(vol if frame is not None else vol[0], u, frame, value_range)
    d = model(u, tn, key, wkey) - ref
    value = d.abs().mean() if loss == "l1" else (d * d).mean()
    value.backward()
    grads = {name: torch.zeros_like(p) if p.grad is None else p.grad.clone()  # F = 0: an empty grid
             for name, p in model.named_parameters()}
    model.zero_grad(set_to_none=True)
    return float(value.detach()), float((d.detach() ** 2).mean()), grads


def _assert_matches(model, grads, tol=2e-5):
    for name, p in model.named_parameters():
        if p.numel() == 0:
            continue
        scale = float(grads[name].abs().max()) or 1.0
        err = float((p.grad - grads[name]).abs().max()) / scale
        assert err < tol, f"{name}: relative error {err:.2e}"


@pytest.mark.parametrize("loss", ["l1", "l2"])
@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.hidden_layers}x{c.channels}-F{c.latent_features}-{c.activation}")
def test_step_matches_autograd(cfg, loss):
    model = _model(cfg)
    vol, value_range = _volume(np.uint8)
    u = _positions(1000)
    want_loss, want_mse, grads = _autograd(model, vol, value_range, loss, u)
    step = FusedStep(model, vol, value_range, loss, threads=2)
    got_loss, got_mse = step(step.plan(u))
    assert got_loss == pytest.approx(want_loss, rel=1e-5) and got_mse == pytest.approx(want_mse, rel=1e-5)
    _assert_matches(model, grads)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_every_kept_dtype_is_its_own_target(dtype):
    """The reference is interpolated from the frames in their source dtype (a float16 volume by
    its bits), normalised by the value range, as reference_at does."""
    model = _model(NetworkConfig(latent_res=(5, 5, 5)))
    vol, value_range = _volume(dtype)
    u = _positions(700)
    want_loss, _, grads = _autograd(model, vol, value_range, "l2", u)
    step = FusedStep(model, vol, value_range, "l2", threads=1)
    got_loss, _ = step(step.plan(u))
    assert got_loss == pytest.approx(want_loss, rel=1e-5)
    _assert_matches(model, grads)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_keyframed_sequence_matches_autograd(threads):
    """Each sample interpolates its keyframe pair's grids (16 corners) against its own frame:
    the gradient of both keyframes, with the time input, split over any number of threads
    (whose latent-row ranges overlap where the keyframes do)."""
    cfg = NetworkConfig(latent_res=(4, 5, 3), time_encoding="direct")
    model = _model(cfg, keyframes=3)
    vol, value_range = _volume(np.int16, frames=4)
    n = 1500
    rng = np.random.default_rng(2)
    u = _positions(n)
    frame = torch.from_numpy(rng.integers(0, 4, n))
    key = torch.from_numpy(rng.integers(0, 3, n))
    wkey = torch.from_numpy(rng.random(n).astype(np.float32))
    wkey[key == 2] = 0.0  # the last keyframe has no successor
    tn = torch.from_numpy(rng.random(n).astype(np.float32))
    want_loss, want_mse, grads = _autograd(model, vol, value_range, "l1", u, frame, key, wkey, tn)
    step = FusedStep(model, vol, value_range, "l1", threads)
    got_loss, got_mse = step(step.plan(u, frame, key, wkey, tn))
    assert got_loss == pytest.approx(want_loss, rel=1e-5) and got_mse == pytest.approx(want_mse, rel=1e-5)
    _assert_matches(model, grads)


def test_same_batch_same_gradients_bit_for_bit():
    model = _model(NetworkConfig(latent_res=(8, 8, 8)))
    vol, value_range = _volume(np.uint8, shape=(20, 20, 20))
    u = _positions(5000)
    runs = []
    for _ in range(2):
        step = FusedStep(model, vol, value_range, "l1", threads=2)
        for _ in range(2):  # a step reuses its buffers: nothing of the last one may leak in
            step(step.plan(u))
            runs.append([p.grad.clone() for p in model.parameters()])
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other))


@pytest.mark.slow  # two 20-epoch trainings; the steps themselves are compared by default
def test_training_with_the_fused_step_matches_autograd(shared_data, monkeypatch):
    """Same seed, same schedule, same samples: the fused step's network is as good as
    autograd's (the two differ only in float rounding and Adam's summation order)."""
    from neuvol.core.volume.files import read_volume

    vol = read_volume(shared_data / "volumes" / "neghip_66x66x66_uint8.raw")
    data = vol.data.astype(np.float32) / 255.0
    settings = TrainSettings(epochs=20, samples_per_epoch=1 << 18, seed=3)
    cfg = NetworkConfig(latent_res=(10, 10, 10))
    fused = train(data, cfg, settings)
    monkeypatch.setattr(trainer, "_fused_step", lambda *args: None)
    autograd = train(data, cfg, settings)
    assert fused.psnr_estimate_db > 29.0  # measured 30.6 dB, autograd's the same to 0.01 dB
    assert abs(fused.psnr_estimate_db - autograd.psnr_estimate_db) < 0.2, (fused.psnr_estimate_db,
                                                                          autograd.psnr_estimate_db)



@pytest.mark.slow  # two 20-epoch trainings
def test_rate_training_is_the_same_with_either_step(shared_data, monkeypatch):
    """With the rate term the fused step reads the noisy (then rounded) table and autograd
    carries the gradient through it straight to the values: the same training either way."""
    from neuvol.core.train.latent_rate import RateSettings
    from neuvol.core.volume.files import read_volume

    vol = read_volume(shared_data / "volumes" / "neghip_66x66x66_uint8.raw")
    data = vol.data.astype(np.float32) / 255.0
    settings = TrainSettings(epochs=20, samples_per_epoch=1 << 18, seed=3,
                             rate=RateSettings(step=0.0625, bits_per_value=2.0))
    cfg = NetworkConfig(latent_res=(14, 14, 14))
    fused = train(data, cfg, settings)
    monkeypatch.setattr(trainer, "_fused_step", lambda *args: None)
    autograd = train(data, cfg, settings)
    assert fused.psnr_estimate_db > 28.0
    assert abs(fused.psnr_estimate_db - autograd.psnr_estimate_db) < 0.3, (fused.psnr_estimate_db,
                                                                          autograd.psnr_estimate_db)
    assert fused.rate["bits_per_value"] == pytest.approx(autograd.rate["bits_per_value"], rel=0.05)
