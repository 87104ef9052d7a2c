"""Training on real data: it learns, it is deterministic, it stops when told, and it is worth
more than a grid of the same bytes."""
import sys
from pathlib import Path

import numpy as np
import pytest

from neuvol.core import CompressSettings, compress
from neuvol.core.model.config import NetworkConfig
from neuvol.core.train.settings import TrainSettings
from neuvol.core.train.trainer import train
from neuvol.core.volume.files import read_volume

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


class FakeClock:
    """Seconds that pass only when the trainer looks at the clock, so a time-limit test measures
    the trainer's bookkeeping, not how busy a shared 2-core machine is."""

    def __init__(self, tick: float):
        self.now, self.tick, self.reads = 0.0, tick, 0

    def __call__(self) -> float:
        self.now += self.tick
        self.reads += 1
        return self.now


def test_time_limit_stops_on_time_and_keeps_the_best(neghip):
    data = (neghip.data.astype(np.float32) / 255.0)
    runs = []
    for _ in range(2):
        clock = FakeClock(0.01)
        r = train(data, NetworkConfig(latent_res=(8, 8, 8)), TrainSettings(epochs=10**6, time_limit=3.0),
                  clock=clock)
        runs.append(r)
        assert r.stopped == "time limit"
        # The limit is checked before every step: the run ends within a step of it (a step reads
        # the clock twice, the end of an epoch and of the run a few more times), not after the
        # epoch or a final pass.
        assert 3.0 <= r.seconds <= 3.0 + 8 * clock.tick
        assert r.best_loss == min(r.history)
    # ~150 steps of 17 per epoch: the epoch count follows the clock alone, identically each time.
    assert runs[0].epochs == runs[1].epochs and 6 <= runs[0].epochs <= 10
    assert runs[0].history == runs[1].history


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
