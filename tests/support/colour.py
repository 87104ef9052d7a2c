"""Colour as a display shows it, for comparing viewport drawings with F12 (numpy only)."""
from __future__ import annotations

import numpy as np


def srgb(rgba: np.ndarray) -> np.ndarray:
    """What Standard on an sRGB display shows of premultiplied scene-linear RGBA (alpha kept)."""
    c = np.clip(rgba[..., :3], 0.0, 1.0)
    shown = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.concatenate([shown, rgba[..., 3:]], axis=-1)


def lab(display: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of sRGB display values (..., 3)."""
    c = np.clip(display, 0.0, 1.0)
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = linear @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    xyz /= np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def delta_e(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """CIE76 colour difference per pixel of two sRGB display images."""
    return np.linalg.norm(lab(a) - lab(b), axis=-1)
