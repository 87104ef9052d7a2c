"""The benchmark's baselines keep their byte budgets and fit what they claim to fit."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import baselines as B  # noqa: E402

NEGHIP = REPO / ".." / "shared" / "data" / "volumes" / "neghip_66x66x66_uint8.raw"


@pytest.fixture(scope="module")
def neghip() -> np.ndarray:
    return np.fromfile(NEGHIP, dtype=np.uint8).reshape(66, 66, 66)


# Lowest share of the budget each method must use: the grids lose a little to integer dims,
# zfp's fixed-accuracy sizes move in whole bit planes (tolerance steps by powers of two).
MIN_FILL = {"ls_grid_8bit": 0.9, "lowpass_grid": 0.9, "sz3": 0.99, "sperr": 0.99, "zfp": 0.8}


@pytest.mark.parametrize("method", sorted(B.BASELINES))
@pytest.mark.parametrize("ratio", [10, 30])
def test_baseline_fills_but_respects_budget(neghip, method, ratio):
    target = neghip.nbytes // ratio
    result = B.BASELINES[method].run(neghip, target)
    assert result.name == method
    assert result.recon.shape == neghip.shape and result.recon.dtype == np.float64
    assert MIN_FILL[method] * target <= result.nbytes <= target
    assert np.isfinite(result.recon).all()
    assert B.psnr(neghip, result.recon) > 24.0


@pytest.mark.parametrize("method", ["ls_grid_8bit", "lowpass_grid", "sz3", "sperr"])
def test_high_ratio_still_within_budget(neghip, method):
    target = neghip.nbytes // 300
    result = B.BASELINES[method].run(neghip, target)
    assert 0.9 * target <= result.nbytes <= target


def test_zfp_reports_an_unreachable_budget(neghip):
    # 66³ has 17³ zfp blocks; even an all-zero stream needs more than 1:300 of the voxel bytes.
    with pytest.raises(B.BudgetUnreachable):
        B.zfp(neghip, neghip.nbytes // 300)


def test_float_source_is_compressed_as_is():
    rng = np.random.default_rng(0)
    data = np.cumsum(rng.standard_normal((20, 24, 28)), axis=2).astype(np.float64)
    for method in ("sz3", "sperr", "zfp"):
        result = B.BASELINES[method].run(data, data.nbytes // 8)
        assert result.nbytes <= data.nbytes // 8
        assert B.psnr(data, result.recon) > 30.0


@pytest.mark.parametrize("method", ["sz3", "sperr", "zfp"])
def test_codecs_see_the_true_axis_order(method):
    # A codec handed the wrong dims decorrelates the data and loses quality in a way that depends
    # on the orientation (the HDF5 SPERR filter did: 46.2 / 45.7 / 41.5 dB for these three on
    # fuel before the fix, 56-57 dB after). Right dims make orientation nearly irrelevant.
    fuel = np.fromfile(NEGHIP.with_name("fuel_64x33x32_uint8.raw"), dtype=np.uint8).reshape(32, 33, 64)
    target = fuel.nbytes // 10
    scores = []
    for axes in [(0, 1, 2), (2, 1, 0), (1, 0, 2)]:
        view = np.ascontiguousarray(fuel.transpose(axes))
        scores.append(B.psnr(view, B.BASELINES[method].run(view, target).recon))
    assert max(scores) - min(scores) < 2.0


def test_texture_read_follows_the_cuda_convention():
    # 2 texels at 0.25, 0.75; 4 voxel centres at 0.125 .. 0.875: the outer ones clamp.
    m = B.linear_resample_matrix(4, 2)
    np.testing.assert_allclose(m, [[1, 0], [0.75, 0.25], [0.25, 0.75], [0, 1]])
    np.testing.assert_array_equal(B.linear_resample_matrix(7, 7), np.eye(7))
    grid = np.arange(2 * 3 * 4, dtype=np.float64).reshape(2, 3, 4)
    up = B.upsample(grid, (4, 6, 8))
    assert up.shape == (4, 6, 8)
    # Separable read: z-axis weights of voxel 1 are (0.75, 0.25) at any (y, x).
    np.testing.assert_allclose(up[1], 0.75 * B.upsample(grid[:1], (1, 6, 8))[0]
                               + 0.25 * B.upsample(grid[1:], (1, 6, 8))[0])


def test_grid_shape_fills_texels_and_follows_aspect():
    assert B.grid_shape((66, 66, 66), 10**6) == (66, 66, 66)
    r = B.grid_shape((32, 33, 64), 2000)
    assert np.prod(r) <= 2000 and np.prod(r) >= 0.9 * 2000
    assert r[2] > r[1] >= r[0] - 1
    r = B.grid_shape((4, 100, 100), 10000)
    assert r[0] in (2, 3) and np.prod(r) <= 10000 and abs(r[1] - r[2]) <= 1


def _normal_residual(data: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Uᵀ(U g − d): zero exactly at the least-squares grid."""
    err = B.upsample(grid, data.shape) - data
    mats = tuple(B.linear_resample_matrix(n, r).T for n, r in zip(data.shape, grid.shape))
    return B.apply_separable(err, mats)


@pytest.mark.parametrize("ratio", [10, 100, 1000])
def test_ls_grid_is_least_squares_and_beats_lowpass(neghip, ratio):
    data = neghip.astype(np.float64)
    r = B.grid_shape(data.shape, neghip.nbytes // ratio - B.GRID_HEADER_BYTES)
    ls = B.ls_grid_fit(data, r)
    scale = np.abs(B.apply_separable(data, tuple(B.linear_resample_matrix(n, k).T
                                                 for n, k in zip(data.shape, r)))).max()
    assert np.abs(_normal_residual(data, ls)).max() < 1e-9 * scale

    def mse(grid):
        return float(np.mean((B.upsample(grid, data.shape) - data) ** 2))

    lowpass = B.lowpass_grid_fit(data, r)
    assert mse(ls) < mse(lowpass)
    # The LS grid overshoots the data range (about 2x on neghip), so 8 bits are coarser for it;
    # quantisation still costs it well under 0.1 dB, far less than its lead over low-pass, so the
    # ordering survives what is actually stored.
    assert B.psnr(data, B.upsample(B.quantise_8bit(ls), data.shape)) > B.psnr(
        data, B.upsample(ls, data.shape)) - 0.1
    target = neghip.nbytes // ratio
    assert B.psnr(neghip, B.ls_grid_8bit(neghip, target).recon) > B.psnr(
        neghip, B.lowpass_grid(neghip, target).recon) + 1.0


def test_full_resolution_ls_grid_reproduces_data_to_8_bits(neghip):
    result = B.ls_grid_8bit(neghip, neghip.size + B.GRID_HEADER_BYTES)
    assert result.nbytes == neghip.size + B.GRID_HEADER_BYTES
    step = (float(neghip.max()) - float(neghip.min())) / 255.0
    assert np.abs(result.recon - neghip).max() <= 0.5 * step + 1e-4
    # Integer data 0..255 on a 0..255 range quantises exactly.
    if neghip.min() == 0 and neghip.max() == 255:
        np.testing.assert_allclose(result.recon, neghip, atol=1e-4)


def test_psnr_is_over_the_reference_range():
    ref = np.array([0.0, 10.0, 5.0, 5.0])
    recon = ref + np.array([1.0, -1.0, 1.0, -1.0])
    assert B.psnr(ref, recon) == pytest.approx(20.0)
    assert B.psnr(ref, ref) == np.inf
