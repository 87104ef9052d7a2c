"""Image quality between two renders (docs/rendering.md §10), via scikit-image.

Both compare the premultiplied colour clipped to [0, 1], i.e. the images over black: what a viewer
sees, and it weighs a pixel's colour by its coverage so faint haze does not dominate.
"""
from __future__ import annotations

import numpy as np


def _over_black(rgba: np.ndarray) -> np.ndarray:
    a = np.asarray(rgba, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3|4) image, got shape {a.shape}")
    return np.clip(a[..., :3], 0.0, 1.0)


def psnr(reference: np.ndarray, test: np.ndarray) -> float:
    """dB over data range 1; inf for identical images."""
    from skimage.metrics import peak_signal_noise_ratio  # optional: Blender's Python has no scikit-image

    a, b = _over_black(reference), _over_black(test)
    if np.array_equal(a, b):
        return float("inf")
    return float(peak_signal_noise_ratio(a, b, data_range=1.0))


def ssim(reference: np.ndarray, test: np.ndarray) -> float:
    """Mean SSIM over RGB, Gaussian 11x11 window (sigma 1.5) as in Wang et al. 2004."""
    from skimage.metrics import structural_similarity  # optional: Blender's Python has no scikit-image

    a, b = _over_black(reference), _over_black(test)
    return float(structural_similarity(a, b, data_range=1.0, channel_axis=-1, gaussian_weights=True,
                                       sigma=1.5, use_sample_covariance=False))
