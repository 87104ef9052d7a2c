"""Time in sequence assets: per-keyframe quantisation, interpolation between keyframe grids,
training and decoding agreeing on where a time sits between keyframes."""
import numpy as np
import pytest
import torch

from neuvol.core.asset.format import load_asset_bytes
from neuvol.core.pipeline.compress import build_asset, keyframe_times, training_frames
from neuvol.core.model.config import NetworkConfig
from neuvol.core.evaluation.evaluator import Evaluator, decode_normalised
from neuvol.core.model.torch_fvsrn import FVSRN
from neuvol.core.train.settings import TrainSettings
from neuvol.core.train.trainer import FrameTimes, train
from neuvol.core.volume.volume import Volume

CFG = NetworkConfig(channels=16, hidden_layers=2, latent_features=16, latent_res=(4, 5, 3), time_encoding="latent")


def _asset(model, cfg, keys, dims=(6, 7, 5)):
    x, y, z = dims
    asset = build_asset(model, cfg, Volume(np.zeros((z, y, x), np.float32)), (0.0, 1.0), {}, keys)
    return load_asset_bytes(asset.to_bytes())


def _as_stored(model, asset):
    """The torch model with exactly the asset's parameters (fp16 weights, dequantised grids)."""
    with torch.no_grad():
        for layer, w, b in zip(model.layers, asset.weights, asset.biases):
            layer.weight.copy_(torch.from_numpy(w.astype(np.float32)))
            layer.bias.copy_(torch.from_numpy(b.astype(np.float32)))
        f = asset.config.latent_features
        model.latent.copy_(torch.stack([torch.from_numpy(g.dequantised().reshape(f, -1).T.copy())
                                        for g in asset.grids]))
    return model


def _points(n=500, seed=1):
    return np.random.default_rng(seed).random((n, 3)).astype(np.float32)


def test_each_keyframe_grid_keeps_its_own_quantisation_range():
    """The research code decoded every grid with grid 0's scale; a grid with a 100x wider range
    would then decode to garbage. Each grid carries and uses its own lo/hi."""
    torch.manual_seed(0)
    model = FVSRN(CFG, keyframes=2)
    with torch.no_grad():
        model.latent[0] = torch.rand_like(model.latent[0]) * 0.2
        model.latent[1] = torch.rand_like(model.latent[1]) * 40.0 - 25.0
    asset = _asset(model, CFG, [3.0, 8.0])
    lat = model.latent.detach().numpy()
    for k, g in enumerate(asset.grids):
        assert np.allclose(g.lo, lat[k].min(0), atol=1e-6) and np.allclose(g.hi, lat[k].max(0), atol=1e-6)
        # one quantisation step of this grid's own range, not of grid 0's
        step = (g.hi - g.lo) / 255
        assert np.abs(g.dequantised().reshape(16, -1).T - lat[k]).max() <= 0.51 * step.max()
    assert not np.allclose(asset.grids[0].lo, asset.grids[1].lo)
    u = _points()
    stored = _as_stored(FVSRN(CFG, keyframes=2), asset)
    with torch.no_grad():
        want = stored(torch.from_numpy(u), None, torch.zeros(len(u), dtype=torch.long), torch.ones(len(u))).numpy()
    got = Evaluator(asset).sample_raw(u, 8.0)
    assert np.allclose(got, want, atol=2e-4)
    # and what grid 0's scale would have given is far off
    g1 = asset.grids[1]
    wrong = type(g1)(g1.q, asset.grids[0].lo, asset.grids[0].hi)
    bad = load_asset_bytes(asset.to_bytes())
    bad.grids[1] = wrong
    assert np.abs(Evaluator(bad).sample_raw(u, 8.0) - want).max() > 100 * 2e-4


def test_time_at_a_keyframe_is_that_keyframe_and_between_is_the_lerp_of_grids():
    torch.manual_seed(1)
    model = FVSRN(CFG, keyframes=3)
    keys = [10.0, 20.0, 24.0]
    asset = _asset(model, CFG, keys)
    u = _points()
    ev = Evaluator(asset)
    for k, t in enumerate(keys):
        alone = load_asset_bytes(asset.to_bytes())
        alone.grids, alone.keyframes = [asset.grids[k]], [0.0]
        assert np.array_equal(ev.sample_raw(u, t), Evaluator(alone).sample_raw(u))
    # t = 21 is a quarter of the way from keyframe 20 to 24: the blended latent table
    stored = _as_stored(FVSRN(CFG, keyframes=3), asset)
    with torch.no_grad():
        want = stored(torch.from_numpy(u), None, torch.ones(len(u), dtype=torch.long), torch.full((len(u),), 0.25))
    assert np.allclose(ev.sample_raw(u, 21.0), want.numpy(), atol=2e-4)
    # outside the keyframes the evaluator holds the end frames
    assert np.array_equal(ev.sample_raw(u, 5.0), ev.sample_raw(u, 10.0))
    assert np.array_equal(ev.sample_raw(u, 99.0), ev.sample_raw(u, 24.0))


@pytest.mark.parametrize("encoding", ["latent", "direct"])
def test_trainer_and_evaluator_put_a_time_at_the_same_place(encoding):
    cfg = NetworkConfig(channels=16, hidden_layers=1, latent_features=16, latent_res=(2, 2, 2), time_encoding=encoding)
    keys = (0.0, 10.0, 20.0, 29.0)
    times = (0.0, 4.0, 10.0, 17.5, 28.0, 29.0)
    a, w, tn = FrameTimes(times, keys).keys(encoding)
    ev = Evaluator(_asset(FVSRN(cfg, len(keys)), cfg, list(keys)))
    for i, t in enumerate(times):
        ka, kb, wb, tt = ev.asset.time_weights(t)
        # the model blends key a and a + 1 with weight w; the evaluator keys a, b with weight wb
        assert (int(a[i]), int(a[i]) + 1) == (ka, kb)
        assert float(w[i]) == pytest.approx(wb, abs=1e-6) and float(tn[i]) == pytest.approx(tt, abs=1e-6)


def test_keyframes_cover_the_last_frame_and_are_always_trained():
    frames = list(range(60))
    keys = keyframe_times(frames, 10)
    assert keys == [0, 10, 20, 30, 40, 50, 59]
    trained = [frames[i] for i in training_frames(frames, 2, keys)]
    assert set(trained) == set(range(0, 60, 2)) | {59}
    assert keyframe_times([4, 6, 8, 10], 2) == [4, 8, 10]


def test_two_frame_sequence_midpoint_is_the_trained_midpoint():
    """Two keyframes trained on two different frames: the decoded midpoint is the trained network
    at half way between the grids (not either frame, not a clamped end), at frame numbers 10 and 14."""
    z = y = x = 12
    g = (np.arange(x) + 0.5) / x
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    blob = lambda cx: np.exp(-((xx - cx) ** 2 + (yy - 0.5) ** 2 + (zz - 0.5) ** 2) / 0.02)
    stack = np.stack([blob(0.3), blob(0.7)]).astype(np.float32)
    cfg = NetworkConfig(channels=16, hidden_layers=2, latent_features=16, latent_res=(6, 6, 6), time_encoding="direct")
    times = FrameTimes((10.0, 14.0), (10.0, 14.0))
    result = train(stack, cfg, TrainSettings(epochs=12, samples_per_epoch=2**15, batch_size=4096, lr=0.02,
                                             threads=1), times=times)
    asset = _asset(result.model, cfg, [10.0, 14.0], dims=(x, y, z))
    assert asset.config.time_encoding == "direct"
    rmse = lambda a, b: float(np.sqrt(np.mean((a - b) ** 2)))
    for t, frame, other in ((10.0, stack[0], stack[1]), (14.0, stack[1], stack[0])):
        # Each keyframe learned its own frame: measured 0.015. The bound must fail the wrong
        # answers, an all-zero field (0.075) and the frames swapped (0.105), with room to spare.
        assert min(rmse(0.0, frame), rmse(other, frame)) > 1.5 * 0.04
        decoded = decode_normalised(asset, time=t)
        assert rmse(decoded, frame) < 0.04
        assert rmse(decoded, frame) < 0.25 * rmse(decoded, other)  # far nearer its own frame than the other
    mid = decode_normalised(asset, time=12.0)
    stored = _as_stored(FVSRN(cfg, 2), asset)
    from neuvol.core.evaluation.evaluator import voxel_centres

    u = torch.from_numpy(voxel_centres((x, y, z)))
    n = len(u)
    with torch.no_grad():
        want = stored(u, torch.full((n,), 0.5), torch.zeros(n, dtype=torch.long), torch.full((n,), 0.5))
    assert np.allclose(mid.ravel(), np.clip(want.numpy(), 0, 1), atol=2e-4)
    ends = [decode_normalised(asset, time=t) for t in (10.0, 14.0)]
    assert min(np.abs(mid - e).max() for e in ends) > 0.05  # it is neither end
