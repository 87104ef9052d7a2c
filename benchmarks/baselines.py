"""Baseline codecs that fV-SRN is compared against at the same compression ratio.

Every baseline has the signature `(data, target_bytes) -> Result`: `data` is a (Z, Y, X) array in
the source dtype, `target_bytes` the byte budget the method must not exceed, and the result holds
the reconstruction at voxel centres (float64) and the real compressed size. Integer sources are
compressed as float32 of their values; the ratio's numerator stays the source's own bytes, so a
codec gets no credit for the dtype widening.

Two baselines are grids without a network, sampled like the latent grid (CUDA texture convention,
`docs/model.md`): texel i's centre at (i + 0.5) / R, voxel v's centre at (v + 0.5) / N, clamp at
the borders, 8-bit storage with a global (min, max). They answer "does the network earn its
bytes?". `ls_grid_8bit` is the best such grid in least squares; `lowpass_grid` is the fV-SRN
paper's baseline (Gaussian low-pass, then downsampling). The others are the error-bounded
scientific codecs SZ3, SPERR and zfp, driven to the budget by searching their quality knob.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Callable

import h5py
import hdf5plugin
import numpy as np
import zfpy
from pysz import sz, szAlgorithm, szConfig, szErrorBoundMode
from scipy.ndimage import gaussian_filter

# A grid asset stores its three dims (uint16) and the quantisation range (two float32) besides
# one byte per texel.
GRID_HEADER_BYTES = 3 * 2 + 2 * 4


@dataclass
class Result:
    """recon: float64 (Z, Y, X) reconstruction; nbytes: compressed size actually produced;
    detail: the parameters the method ended up with, for the results table."""

    recon: np.ndarray
    nbytes: int
    name: str
    detail: str = ""


class BudgetUnreachable(Exception):
    """The method cannot get under the byte budget at any setting (headers alone exceed it)."""


def psnr(ref: np.ndarray, recon: np.ndarray) -> float:
    """20·log10((max − min) / RMSE) over ref's data range, the one PSNR every method is scored by."""
    ref = np.asarray(ref, dtype=np.float64)
    lo, hi = float(ref.min()), float(ref.max())
    if hi == lo:
        raise ValueError("PSNR is undefined for a constant reference volume")
    rmse = math.sqrt(float(np.mean((ref - np.asarray(recon, dtype=np.float64)) ** 2)))
    return math.inf if rmse == 0.0 else 20.0 * math.log10((hi - lo) / rmse)


def linear_resample_matrix(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) matrix of 1-D linear interpolation between two cell-centred samplings.

    Output sample j sits at (j + 0.5) / n_out, input sample i at (i + 0.5) / n_in; positions
    beyond the first/last input centre clamp to the border sample, as CUDA textures with clamp
    addressing do. With n_in = R texels and n_out = N voxels this is the texture read along one
    axis; the other way round it is point sampling of a voxel grid at texel centres.
    """
    x = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    x = np.clip(x, 0.0, n_in - 1)
    i0 = np.minimum(np.floor(x).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w = x - i0
    m = np.zeros((n_out, n_in))
    rows = np.arange(n_out)
    np.add.at(m, (rows, i0), 1.0 - w)
    np.add.at(m, (rows, i1), w)
    return m


def apply_separable(volume: np.ndarray, mats: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """Apply (Mz ⊗ My ⊗ Mx) to a (Z, Y, X) array, one axis at a time; x first since that axis
    is contiguous and the grids shrink the array most there when fitting."""
    mz, my, mx = mats
    out = np.tensordot(volume, mx, axes=([2], [1]))          # (Z, Y, Rx)
    out = np.tensordot(out, my, axes=([1], [1]))              # (Z, Rx, Ry)
    out = np.tensordot(out, mz, axes=([0], [1]))              # (Rx, Ry, Rz)
    return np.ascontiguousarray(out.transpose(2, 1, 0))


def upsample(grid: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Trilinear texture read of a (Rz, Ry, Rx) grid at the voxel centres of a (Z, Y, X) volume."""
    mats = tuple(linear_resample_matrix(n, r) for n, r in zip(shape, grid.shape))
    return apply_separable(np.asarray(grid, dtype=np.float64), mats)


def grid_shape(shape: tuple[int, int, int], texels: int) -> tuple[int, int, int]:
    """(Rz, Ry, Rx) with Rz·Ry·Rx <= texels, as many texels as fit, aspect following the volume.

    The ideal is the volume's dims scaled by one factor; among integer shapes within one texel
    of it per axis, the one with most texels wins, then the one closest in aspect.
    """
    n = np.array(shape, dtype=np.float64)
    if texels >= np.prod(n):
        return tuple(int(v) for v in shape)
    if texels < 1:
        raise BudgetUnreachable(f"{texels} texels: no grid fits")
    ideal = n * (texels / np.prod(n)) ** (1.0 / 3.0)
    candidates = [
        range(max(1, int(math.floor(ideal[a])) - 1), min(int(n[a]), int(math.ceil(ideal[a])) + 1) + 1)
        for a in range(3)
    ]
    best, best_key = (1, 1, 1), None
    for rz in candidates[0]:
        for ry in candidates[1]:
            for rx in candidates[2]:
                r = (rz, ry, rx)
                count = rz * ry * rx
                if count > texels:
                    continue
                key = (count, -float(np.sum(np.abs(np.log(np.array(r) / ideal)))))
                if best_key is None or key > best_key:
                    best, best_key = r, key
    return best


def quantise_8bit(grid: np.ndarray) -> np.ndarray:
    """The grid as it decodes after uint8 storage with a global float32 (min, max)."""
    lo, hi = np.float32(grid.min()), np.float32(grid.max())
    if hi == lo:
        return np.full_like(grid, float(lo), dtype=np.float64)
    scale = float(hi) - float(lo)
    q = np.clip(np.rint((grid - float(lo)) / scale * 255.0), 0, 255).astype(np.uint8)
    return float(lo) + q.astype(np.float64) / 255.0 * scale


def ls_grid_fit(data: np.ndarray, grid: tuple[int, int, int]) -> np.ndarray:
    """The float grid whose texture read best fits data in least squares.

    The read is U = Uz ⊗ Uy ⊗ Ux and pinv of a Kronecker product is the Kronecker product of the
    pinvs, so the exact LS solution is three small pseudo-inverses applied separably.
    """
    mats = tuple(np.linalg.pinv(linear_resample_matrix(n, r)) for n, r in zip(data.shape, grid))
    return apply_separable(np.asarray(data, dtype=np.float64), mats)


def lowpass_grid_fit(data: np.ndarray, grid: tuple[int, int, int]) -> np.ndarray:
    """Gaussian low-pass (σ from the per-axis subsampling factor f, σ = (f − 1) / 2 voxels, the
    anti-aliasing rule scikit-image uses) followed by sampling at the texel centres."""
    src = np.asarray(data, dtype=np.float64)
    sigma = [max(0.0, (n / r - 1.0) / 2.0) for n, r in zip(src.shape, grid)]
    filtered = gaussian_filter(src, sigma=sigma, mode="nearest")
    mats = tuple(linear_resample_matrix(r, n) for n, r in zip(src.shape, grid))
    return apply_separable(filtered, mats)


def _grid_baseline(fit: Callable[[np.ndarray, tuple[int, int, int]], np.ndarray], name: str,
                   data: np.ndarray, target_bytes: int) -> Result:
    r = grid_shape(data.shape, target_bytes - GRID_HEADER_BYTES)
    stored = quantise_8bit(fit(data, r))
    return Result(upsample(stored, data.shape), int(np.prod(r)) + GRID_HEADER_BYTES, name,
                  f"grid {r[2]}x{r[1]}x{r[0]}")


def ls_grid_8bit(data: np.ndarray, target_bytes: int) -> Result:
    """Grid without a network: the least-squares-optimal 8-bit latent-style grid."""
    return _grid_baseline(ls_grid_fit, "ls_grid_8bit", data, target_bytes)


def lowpass_grid(data: np.ndarray, target_bytes: int) -> Result:
    """The fV-SRN paper's baseline: low-pass filtered, downsampled 8-bit grid."""
    return _grid_baseline(lowpass_grid_fit, "lowpass_grid", data, target_bytes)


def _as_float(data: np.ndarray) -> np.ndarray:
    if data.dtype in (np.float32, np.float64):
        return np.ascontiguousarray(data)
    return np.ascontiguousarray(data, dtype=np.float32)


def _largest_under_budget(encode: Callable[[float], tuple[int, object]], lo: float, hi: float,
                          target_bytes: int, iterations: int) -> tuple[float, int, object]:
    """Bisect (in log space) a knob whose growth shrinks the output, keeping the largest output
    that fits. Sizes are only roughly monotonic in the knob, so every probe is a candidate."""
    size_hi, payload_hi = encode(hi)
    if size_hi > target_bytes:
        raise BudgetUnreachable(f"{size_hi} bytes at the coarsest setting > budget {target_bytes}")
    best = (hi, size_hi, payload_hi)
    a, b = math.log(lo), math.log(hi)
    for _ in range(iterations):
        mid = 0.5 * (a + b)
        size, payload = encode(math.exp(mid))
        if size <= target_bytes:
            b = mid
            if size > best[1]:
                best = (math.exp(mid), size, payload)
        else:
            a = mid
    return best


def _value_range(src: np.ndarray) -> float:
    span = float(src.max()) - float(src.min())
    return span if span > 0 else 1.0


def sz3(data: np.ndarray, target_bytes: int) -> Result:
    """SZ3 with an absolute error bound bisected to the budget, per predictor.

    SZ3's default predictor choice (INTERP_LORENZO) decides from a sample and flips between
    predictors as the bound moves, so size is far from monotonic in the bound (on hydrogen a
    10 % larger bound can double the size) and bisection would land anywhere. Each fixed
    predictor is monotonic; we bisect both and keep the better reconstruction, which is what
    the automatic choice is meant to achieve.
    """
    src = _as_float(data)
    span = _value_range(src)
    best: Result | None = None
    best_psnr = -math.inf
    for algo_name, algo in (("interp", szAlgorithm.INTERP), ("lorenzo_reg", szAlgorithm.LORENZO_REG)):
        def encode(bound: float) -> tuple[int, object]:
            cfg = szConfig(src.shape)
            cfg.errorBoundMode = szErrorBoundMode.ABS
            cfg.absErrorBound = bound
            cfg.cmprAlgo = algo
            compressed, _ = sz.compress(src, cfg)
            return int(compressed.nbytes), compressed

        try:
            bound, size, compressed = _largest_under_budget(encode, span * 1e-7, span * 10.0,
                                                            target_bytes, 18)
        except BudgetUnreachable:
            continue
        recon, _ = sz.decompress(compressed, src.dtype, src.shape)
        recon = np.asarray(recon, dtype=np.float64)
        quality = psnr(src, recon)
        if best is None or quality > best_psnr:
            best, best_psnr = Result(recon, size, "sz3", f"{algo_name}, abs eb {bound:.4g}"), quality
    if best is None:
        raise BudgetUnreachable(f"SZ3 cannot produce <= {target_bytes} bytes")
    return best


def _sperr_file(src: np.ndarray, rate: float) -> tuple[int, io.BytesIO]:
    # The filter hands HDF5's dims (slowest first) to SPERR as (nx, ny, nz), x fastest, so a
    # (Z, Y, X) dataset is compressed as if scrambled: on engine at 0.32 bpp that costs 19 dB
    # (34.5 vs 53.1 dB). Declaring the same buffer with the shape reversed (a reshape, not a
    # transpose) makes the filter's reading the true layout.
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.create_dataset("v", data=src.reshape(src.shape[::-1]), chunks=src.shape[::-1],
                         **hdf5plugin.Sperr(rate=rate))
    # Read the size back from a reopened file: the writer's chunk cache would hand back the
    # uncompressed chunk and hide what the filter did.
    with h5py.File(buf, "r") as f:
        size = int(f["v"].id.get_storage_size())
    return size, buf


def sperr(data: np.ndarray, target_bytes: int) -> Result:
    """SPERR (HDF5 filter) in fixed-rate mode; the rate is corrected for SPERR's own header.

    The stored size is the chunk's bytes (`get_storage_size`), without HDF5's file metadata,
    which a real container would not need.
    """
    src = _as_float(data)
    voxels = src.size
    slack = max(16, target_bytes // 1000)
    overhead = 0.0
    best: tuple[float, int, io.BytesIO] | None = None
    for attempt in range(6):
        rate = 8.0 * (target_bytes - overhead) / voxels
        if not 0.0 < rate < 64.0:
            break
        size, buf = _sperr_file(src, rate)
        fits = size <= target_bytes
        if fits and (best is None or size > best[1]):
            best = (rate, size, buf)
        if fits and target_bytes - size <= slack:
            break
        # The header is a near-constant few dozen bytes; measure it, and widen the margin on
        # each overshoot in case the rate itself is not met exactly.
        overhead = size - voxels * rate / 8.0 + (0 if fits else 4 * (attempt + 1))
    if best is None:
        raise BudgetUnreachable(f"SPERR cannot produce <= {target_bytes} bytes")
    rate, size, buf = best
    with h5py.File(buf, "r") as f:
        recon = f["v"][...].reshape(src.shape)
    return Result(np.asarray(recon, dtype=np.float64), size, "sperr", f"{rate:.4g} bpp")


def zfp(data: np.ndarray, target_bytes: int) -> Result:
    """zfp in fixed-accuracy mode with the tolerance bisected to the budget.

    Fixed-accuracy beats fixed-rate in PSNR at equal size, and zfpy 1.0.1's fixed-rate mode
    crashes (heap corruption) at the sub-0.25-bit rates these budgets need.
    """
    src = _as_float(data)
    span = _value_range(src)

    def encode(tolerance: float) -> tuple[int, object]:
        compressed = zfpy.compress_numpy(src, tolerance=tolerance)
        return len(compressed), compressed

    tol, size, compressed = _largest_under_budget(encode, span * 1e-7, span * 10.0, target_bytes, 16)
    recon = zfpy.decompress_numpy(compressed)
    return Result(np.asarray(recon, dtype=np.float64), size, "zfp", f"tol {tol:.4g}")


@dataclass(frozen=True)
class Baseline:
    """A baseline and the highest ratio it is reported at (beyond it the method is meaningless)."""

    run: Callable[[np.ndarray, int], Result]
    max_ratio: float = math.inf


BASELINES: dict[str, Baseline] = {
    "ls_grid_8bit": Baseline(ls_grid_8bit),
    "lowpass_grid": Baseline(lowpass_grid),
    "sz3": Baseline(sz3),
    "sperr": Baseline(sperr),
    "zfp": Baseline(zfp, max_ratio=100.0),
}
