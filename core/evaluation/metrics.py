"""Error measures as ../shared/docs/conventions.md counts them: over the source's data range, at voxel centres."""
from __future__ import annotations

import math

import numpy as np


def mse(reference: np.ndarray, decoded: np.ndarray) -> float:
    """Mean squared error, accumulated in float64 slab by slab to bound memory."""
    ref = reference.reshape(reference.shape[0], -1)
    dec = decoded.reshape(decoded.shape[0], -1)
    total = 0.0
    for i in range(0, ref.shape[0], 16):
        d = ref[i:i + 16].astype(np.float64) - dec[i:i + 16].astype(np.float64)
        total += float(np.einsum("ij,ij->", d, d))
    return total / reference.size


def psnr_from_mse(m: float, data_range: float) -> float:
    if m <= 0:
        return math.inf
    return 20.0 * math.log10(data_range) - 10.0 * math.log10(m)


def psnr(reference: np.ndarray, decoded: np.ndarray, data_range: float | None = None) -> float:
    """20·log10(range / RMSE); range defaults to the reference's max − min."""
    if data_range is None:
        data_range = float(reference.max()) - float(reference.min())
    return psnr_from_mse(mse(reference, decoded), data_range)


def max_abs_error(reference: np.ndarray, decoded: np.ndarray) -> float:
    return float(np.max(np.abs(reference.astype(np.float64) - decoded.astype(np.float64))))
