"""Blinn-Phong with a head light (docs/rendering.md §6).

With the light at the eye, the half vector equals the light and view direction, so one cosine
drives both terms; two-sided, because a density gradient's sign says nothing about which side of
an iso-surface the viewer is on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_GRADIENT = 1e-6  # |d v / d u| below this: no usable normal, the sample stays unshaded


@dataclass(frozen=True)
class Material:
    ambient: float = 0.2
    diffuse: float = 0.7
    specular: float = 0.3
    shininess: float = 32.0


def shade(rgb: np.ndarray, grad_u: np.ndarray, inv_box3: np.ndarray, view_dir: np.ndarray,
          material: Material = Material()) -> np.ndarray:
    """rgb (N, 3), gradients in normalised coordinates (N, 3), inverse of the box matrix's 3x3
    part, unit ray directions (N, 3) in world -> shaded rgb (N, 3)."""
    g = grad_u.astype(np.float32) @ inv_box3.astype(np.float32)  # world gradient M^-T g_u, as rows
    norm = np.sqrt(np.einsum("ij,ij->i", g, g))
    usable = np.sqrt(np.einsum("ij,ij->i", grad_u, grad_u)) >= MIN_GRADIENT
    lam = np.abs(np.einsum("ij,ij->i", g, view_dir.astype(np.float32))) / np.where(usable, norm, 1.0)
    lam = np.minimum(lam, 1.0).astype(np.float32)
    lit = rgb * (material.ambient + material.diffuse * lam)[:, None] + (material.specular * lam ** material.shininess)[:, None]
    return np.where(usable[:, None], lit, rgb).astype(np.float32)
