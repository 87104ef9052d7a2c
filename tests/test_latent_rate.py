"""Quantisation-aware training with a rate term: the CPU passes, the rate controller, the budget,
and that it beats plain 8-bit grids at the same file size on a real volume."""
import json

import numpy as np
import pytest
import torch

from neuvol.core.cpu_kernels import rate as rate_kernels
from neuvol.core.asset.format import load_asset_bytes
from neuvol.core import CompressSettings, compress
from neuvol.core.train.latent_rate import LEVEL_WINDOW, LatentRate
from neuvol.core.train.settings import RateSettings
from neuvol.core.asset.section_coding import entropy_bits

from neuvol.core.volume.volume import Volume
from neuvol.core.volume.files import read_volume


def table(rows=3000, seed=0):
    return (np.random.default_rng(seed).standard_normal((rows, 16)) * 0.3).astype(np.float32)


def test_noise_is_within_half_a_step_and_the_gradient_sees_the_same_noise():
    tab = table()
    fwd, grad = np.empty_like(tab), np.zeros_like(tab)
    step, seed = np.float32(0.0625), np.uint64(12345)
    weight = np.linspace(1, 2, 16).astype(np.float32)
    rate_kernels.forward_table(tab, fwd, step, seed, False, 0, tab.shape[0])
    noise = (fwd - tab) / step
    assert np.abs(noise).max() <= 0.5 + 1e-4 and abs(noise.mean()) < 0.01 and 0.08 < noise.var() < 0.087
    rate_kernels.add_rate_gradient(tab, grad, weight, step, seed, 0, tab.shape[0])
    assert np.array_equal(grad, np.sign(fwd) * weight)
    # rows split between calls give the same noise (threads may share a table)
    part = np.empty_like(tab)
    rate_kernels.forward_table(tab, part, step, seed, False, 0, 1000)
    rate_kernels.forward_table(tab, part, step, seed, False, 1000, tab.shape[0])
    assert np.array_equal(part, fwd)
    rate_kernels.forward_table(tab, part, step, seed + np.uint64(1), False, 0, tab.shape[0])
    assert not np.array_equal(part, fwd)


def test_hard_phase_shows_the_rounded_values():
    tab = table()
    fwd = np.empty_like(tab)
    rate_kernels.forward_table(tab, fwd, np.float32(0.0625), np.uint64(1), True, 0, tab.shape[0])
    assert np.array_equal(fwd, np.rint(tab / np.float32(0.0625)).astype(np.float32) * np.float32(0.0625))


def test_level_counts_and_entropy_match_numpy():
    tab = table(4000)
    counts = np.zeros((2, 16, LEVEL_WINDOW), np.int64)
    rate_kernels.level_counts(tab, 2000, np.float32(0.125), counts)
    q = np.rint(tab / 0.125).astype(np.int64)
    expect = 0.0
    for k in range(2):
        for f in range(16):
            c = np.bincount(q[k * 2000:(k + 1) * 2000, f] + LEVEL_WINDOW // 2, minlength=LEVEL_WINDOW)
            assert np.array_equal(c, counts[k, f])
            p = c[c > 0] / 2000
            expect -= (p * np.log2(p)).sum() * 2000
    assert entropy_bits(counts) == pytest.approx(expect, rel=1e-9)


@pytest.mark.parametrize("target", [0.8, 2.5])
def test_controller_steers_the_coded_size_to_the_target(target):
    """λ moves until the exact entropy of the rounded table meets the target, whether the table
    starts above or below it. The distortion here is a pull towards fixed random values (4.6
    bits per value at this step unconstrained)."""
    torch.manual_seed(0)
    lat = torch.nn.Parameter(torch.randn(1, 2000, 16) * 0.05)
    goal = torch.randn_like(lat) * 0.3
    rate = LatentRate(RateSettings(step=0.0625, bits_per_value=target), lat, seed=0)
    opt = torch.optim.Adam([lat], lr=0.01)
    for _ in range(3000):
        rate.forward_table(0.0)
        lat.grad = (lat.detach() - goal) * 1e-6
        rate.add_gradient()
        opt.step()
        rate.control()
    assert rate.bits_per_value == pytest.approx(target, rel=0.12)


@pytest.fixture(scope="module")
def engine_crop(shared_data):
    """A real CT volume, small enough to train in seconds: the engine block's middle 64³."""
    v = read_volume(shared_data / "volumes" / "engine_256x256x128_uint8.raw")
    z, y, x = (s // 2 for s in v.data.shape)
    return Volume(np.ascontiguousarray(v.data[z - 32:z + 32, y - 32:y + 32, x - 32:x + 32]))


@pytest.mark.slow  # a minute: two engine trainings
def test_rate_training_beats_plain_8bit_at_the_same_budget(shared_data):
    """The whole engine CT at 1:100, 30 epochs each: the rate-trained grid (1.5 coded bits per
    value) holds 37x37x18 texels where the 8-bit grid holds 22x21x10, in files within 10 % of
    each other (the plain grid, coded, leaves ~13 % of its budget unused). Measured: plain 35.3 dB,
    rate 37.3 dB. The margin asked, 1.5 dB, is several times what 10 % more bytes buys a grid
    (~0.3 dB for 15 % on bonsai), so the win is the rate training's, not the bytes'."""
    vol = read_volume(shared_data / "volumes" / "engine_256x256x128_uint8.raw")
    common = dict(ratio=100, epochs=30, seed=0)
    plain = compress(vol, CompressSettings(latent_bits="plain", **common))
    rated = compress(vol, CompressSettings(latent_bits=1.5, **common))
    budget = vol.nbytes // 100
    assert len(plain.asset_bytes) <= budget and len(rated.asset_bytes) <= budget
    assert len(rated.asset_bytes) <= 1.1 * len(plain.asset_bytes)
    assert rated.psnr_db >= plain.psnr_db + 1.5, (plain.psnr_db, rated.psnr_db)
    coding = rated.asset.header["latent_coding"]
    assert coding["method"] == "rate" and coding["bits_per_value"] <= 1.5 * 1.05


@pytest.mark.parametrize("budget", [pytest.param(12000, marks=pytest.mark.slow), 20000,
                                    pytest.param(40000, marks=pytest.mark.slow)])  # 10 s each
def test_the_budget_is_never_exceeded(engine_crop, budget, monkeypatch):
    """Even when training overshoots its rate (forced here by steering to 40 % more bits than
    the budget leaves), the final fit widens the step until the file fits."""
    from neuvol.core.pipeline import compress as compress_module

    original = compress_module._rate

    def greedy(*args, **kwargs):
        r = original(*args, **kwargs)
        return r if r is None else type(r)(step=r.step, bits_per_value=r.bits_per_value * 1.4)
    monkeypatch.setattr(compress_module, "_rate", greedy)
    r = compress(engine_crop, CompressSettings(max_bytes=budget, epochs=20, seed=0, latent_bits=2.0))
    assert len(r.asset_bytes) <= budget
    assert r.asset.header["latent_coding"]["coarsened"] > 1.0
    assert load_asset_bytes(r.asset_bytes).grids[0].q.shape[0] == 16


@pytest.mark.slow  # half a minute of real proxies; tests/test_rd_search.py drives the rules with a scripted trainer
def test_search_picks_one_of_its_proxies_and_records_them(engine_crop, tmp_path, capsys):
    from neuvol.core.asset.format import save_asset
    from neuvol.core.cli import main
    from neuvol.core.pipeline.rd_search import FINALISTS, SEARCH_BITS, Proxy, continued

    r = compress(engine_crop, CompressSettings(ratio=12, epochs=120, seed=0))
    search = r.asset.header["latent_coding"]["search"]
    proxies = search["proxies"]
    first = proxies[:len(SEARCH_BITS)]
    winner = max(first, key=lambda p: p["psnr_db"])["bits"]  # the first of equals, as the search
    # every rate (plain among them) at 16 features, then 32 features at the first round's winner
    screen = [(b, 16) for b in SEARCH_BITS] + [(winner, 32)]
    assert [(p["bits"], p["features"]) for p in proxies[:len(screen)]] == screen
    # then the finals: two rates fitted three times as long (24 epochs of 120 in all), each continued
    finals = proxies[len(screen):]
    assert len(finals) == FINALISTS and len({p["bits"] for p in finals}) == FINALISTS
    assert [p["epochs"] for p in proxies] == [2] * len(screen) + [6] * FINALISTS
    # each finalist's score is its screen fit and its final fit through continued(), to the
    # final run's 120 epochs
    screened = {(p["bits"], p["features"]): Proxy(**p) for p in proxies[:len(screen)]}
    for p in finals:
        short = screened[(p["bits"], p["features"])]
        assert p["continued_db"] == round(continued(short, Proxy(**p), 120), 3)
    best = max(finals, key=lambda p: p["continued_db"])
    assert (search["chosen_bits_per_value"], search["chosen_features"]) == (best["bits"], best["features"])
    assert r.asset.config.latent_features == best["features"]
    assert r.asset.header["latent_coding"]["method"] == ("plain" if best["bits"] is None else "rate")
    assert len(r.asset_bytes) <= engine_crop.nbytes // 12
    path = tmp_path / "a.nvol"
    save_asset(r.asset, path)
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "chosen by search of plain/16F " in text and text.count("(final fit; its curve continued: ") == FINALISTS
    assert main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["latent_coding"]["search"] == search
