"""Training on real data: it learns, it is deterministic, it stops when told, and it is worth
more than a grid of the same bytes."""
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.compress import CompressSettings, compress
from neuvol.core.config import NetworkConfig
from neuvol.core.trainer import TrainSettings, train
from neuvol.core.volume_io import read_volume

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.fixture(scope="module")
def neghip(shared_data):
    return read_volume(shared_data / "volumes" / "neghip_66x66x66_uint8.raw")


def test_network_beats_the_papers_grid_baseline_of_the_same_bytes(neghip):
    """The claim fV-SRN rests on (paper sec. 5.2, Fig. 5 "off"): at equal memory, network +
    latent grid beat a low-pass filtered, downsampled density grid. On neghip at 1:10 that grid
    measures 28.6 dB; 30 epochs of 2^18 samples (~15 s) reach ~30.6 dB."""
    from baselines import lowpass_grid, psnr

    result = compress(neghip, CompressSettings(ratio=10, epochs=30, seed=0))
    grid = lowpass_grid(neghip.data, len(result.asset_bytes))
    assert result.ratio >= 10
    assert result.psnr_db > psnr(neghip.data, grid.recon) + 1.0


@pytest.mark.slow
def test_engine_at_1_100_beats_the_least_squares_grid_by_3_db(shared_data):
    """The issue's target at a realistic ratio: the best 8-bit trilinear grid of the same bytes
    measures 29.4 dB on engine at 1:100; the network reached 37.3 dB in 60 s on 2 cores."""
    from baselines import ls_grid_8bit, psnr

    vol = read_volume(shared_data / "volumes" / "engine_256x256x128_uint8.raw")
    result = compress(vol, CompressSettings(ratio=100, epochs=60, seed=0))
    grid = ls_grid_8bit(vol.data, len(result.asset_bytes))
    assert result.psnr_db > psnr(vol.data, grid.recon) + 3.0


def test_same_seed_same_asset(neghip):
    a = compress(neghip, CompressSettings(ratio=10, epochs=2, seed=7))
    b = compress(neghip, CompressSettings(ratio=10, epochs=2, seed=7))
    c = compress(neghip, CompressSettings(ratio=10, epochs=2, seed=8))
    strip = lambda r: (r.asset.weights, [g.q for g in r.asset.grids])
    for x, y in zip(*[sum(map(list, strip(r)), []) for r in (a, b)]):
        assert np.array_equal(x, y)
    assert not np.array_equal(a.asset.grids[0].q, c.asset.grids[0].q)


def test_time_limit_stops_on_time_and_keeps_the_best(neghip):
    data = (neghip.data.astype(np.float32) / 255.0)
    t = time.perf_counter()
    r = train(data, NetworkConfig(latent_res=(8, 8, 8)), TrainSettings(epochs=10**6, time_limit=3.0))
    assert time.perf_counter() - t < 3.0 + 2.0  # one step of slack plus setup
    assert r.stopped == "time limit" and r.epochs >= 1
    assert r.best_loss == min(r.history)


def test_cancel_flag_and_progress(neghip):
    data = (neghip.data.astype(np.float32) / 255.0)
    seen = []
    r = train(data, NetworkConfig(latent_res=(8, 8, 8)), TrainSettings(epochs=50),
              progress=seen.append, should_stop=lambda: len(seen) >= 2)
    assert r.stopped == "cancelled" and r.epochs == 2
    assert [p.epoch for p in seen] == [1, 2]
    assert all(0 < p.fraction <= 1 and p.psnr_db > 0 and p.eta_s >= 0 for p in seen)


@pytest.mark.parametrize("sampling", ["density", "adaptive"])
def test_importance_sampling_modes_train(neghip, sampling):
    data = (neghip.data.astype(np.float32) / 255.0)
    r = train(data, NetworkConfig(latent_res=(8, 8, 8)),
              TrainSettings(epochs=4, sampling=sampling, resample_every=2, loss="l2"))
    assert r.history[-1] < r.history[0]


def test_vdb_placement_survives_compression(shared_data):
    vol = read_volume(shared_data / "sequences" / "smoke_plume" / "vdb" / "smoke_0030_64x96x64.vdb")
    r = compress(vol, CompressSettings(ratio=2, epochs=1))
    np.testing.assert_allclose(r.asset.index_to_world, vol.index_to_world)
    assert r.asset.dims == vol.dims and r.asset.header["source"]["grid"] == "density"
