"""How good a finished asset is, measured on the asset as saved, in bounded time and memory.

A single volume is decoded at every voxel centre anyway (its empty-space bricks need the whole
decoded field), a slab at a time, so its PSNR is exact and costs only the comparison. A
sequence has no bricks; decoding every voxel of every frame would cost more than a short
training run (118 frames of a small smoke cache: 330 M network evaluations), so by default it is
measured on a random subset of voxel centres of every frame (2^22 in all, at least 2^14 per
frame) and the pooled PSNR is reported with a 95 % confidence interval; `full=True`
(`--full-evaluation`) measures every voxel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..asset.bricks import BrickGrid, brick_grid_from_slabs
from ..asset.format import Asset
from .evaluator import Evaluator, voxel_centres
from .metrics import psnr_from_mse

SEQUENCE_SAMPLES = 1 << 22
CHUNK = 1 << 21  # voxel centres per evaluator call
MIN_FRAME_SAMPLES = 1 << 14


@dataclass
class Quality:
    """Errors in normalised units ([0, 1] over the value range).

    mse: pooled over frames (mean of the frames' MSE); frame_mse: per source frame (sequences).
    samples: voxel centres measured per frame where subsampled (None: every voxel), with
    mse_ci95 the 95 % confidence interval of the pooled MSE.
    """

    mse: float
    max_abs: float
    frame_mse: list[float] | None = None
    samples: int | None = None
    mse_ci95: tuple[float, float] | None = None

    def psnr_ci95_db(self, value_span: float) -> tuple[float, float] | None:
        if self.mse_ci95 is None:
            return None
        lo, hi = self.mse_ci95
        top = max(lo, self.mse * 1e-3)  # a lower MSE bound at 0 would read as infinite PSNR
        return (round(psnr_from_mse(hi * value_span ** 2, value_span), 3),
                round(psnr_from_mse(top * value_span ** 2, value_span), 3))


def _normalised(a: np.ndarray, value_range: tuple[float, float]) -> np.ndarray:
    lo, hi = value_range
    return (np.asarray(a, dtype=np.float32) - np.float32(lo)) / np.float32(hi - lo)


def volume_quality(asset: Asset, source: np.ndarray, value_range: tuple[float, float], brick: int,
                   margin: float) -> tuple[Quality, BrickGrid]:
    """Exact error of a single-volume asset against its (Z, Y, X) source (any dtype, e.g. a
    mapped uint8 file) and the brick grid of the decoded field, from one slab-wise decode."""
    ev = Evaluator(asset)
    dims = asset.dims
    sums = {"sse": 0.0, "max": 0.0}
    x, y, _ = dims

    def decode(a: int, b: int) -> np.ndarray:
        values = ev.sample(voxel_centres(dims, slice(a, b)), None).reshape(b - a, y, x)
        err = (values.astype(np.float64) - _normalised(source[a:b], value_range)).ravel()
        sums["sse"] += float(np.dot(err, err))
        sums["max"] = max(sums["max"], float(np.abs(err).max()))
        return values

    bricks = brick_grid_from_slabs(decode, dims, brick, margin)
    n = dims[0] * dims[1] * dims[2]
    return Quality(sums["sse"] / n, sums["max"]), bricks


def sequence_quality(asset: Asset, frames: list[int], load: Callable[[int], np.ndarray],
                     value_range: tuple[float, float], full: bool = False, seed: int = 0,
                     progress: Callable[[int, int], None] | None = None,
                     samples: int = SEQUENCE_SAMPLES) -> Quality:
    """Error of a sequence asset at every source frame (`load(i)`: frame i of the list, (Z, Y, X)
    in the asset's box), exact with `full`, else on a seeded random subset of voxel centres
    (`samples` in all)."""
    ev = Evaluator(asset)
    dims = asset.dims
    x, y, z = dims
    voxels = x * y * z
    per = voxels if full else min(voxels, max(MIN_FRAME_SAMPLES, samples // len(frames)))
    frame_mse, variances, worst = [], [], 0.0
    for i, n in enumerate(frames):
        data = load(i)
        if per == voxels:
            sse = 0.0
            step = max(1, CHUNK // (x * y))
            for a in range(0, z, step):
                b = min(z, a + step)
                err = (ev.sample(voxel_centres(dims, slice(a, b)), float(n)).astype(np.float64)
                       - _normalised(data[a:b], value_range).ravel())
                sse += float(np.dot(err, err))
                worst = max(worst, float(np.abs(err).max()))
            frame_mse.append(sse / voxels)
            variances.append(0.0)
        else:
            idx = np.random.default_rng([seed, i]).integers(0, voxels, per)
            iz, rem = np.divmod(idx, x * y)
            iy, ix = np.divmod(rem, x)
            u = ((np.stack([ix, iy, iz], 1) + 0.5) / np.array([x, y, z])).astype(np.float32)
            err = ev.sample(u, float(n)).astype(np.float64) - _normalised(data.reshape(-1)[idx], value_range)
            sq = err * err
            frame_mse.append(float(sq.mean()))
            variances.append(float(sq.var(ddof=1)) / per)
            worst = max(worst, float(np.abs(err).max()))
        del data
        if progress is not None:
            progress(i + 1, len(frames))
    mse = float(np.mean(frame_mse))
    if per == voxels:
        return Quality(mse, worst, frame_mse)
    half = 1.96 * math.sqrt(sum(variances)) / len(frames)
    return Quality(mse, worst, frame_mse, per, (max(0.0, mse - half), mse + half))
