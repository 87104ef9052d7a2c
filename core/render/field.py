"""What the renderer samples: a scalar field over the normalised box [0, 1]^3.

The renderer never knows whether it draws a compressed asset or the original grid; both are a
`Field`. `GridField` is the reference (the original voxels, trilinear with the voxel-centre
convention of docs/model.md); the asset evaluator implements the same protocol, so the two can be
rendered by identical code and compared image for image.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from ..asset.bricks import BrickGrid, compute_brick_grid
from ..errors import NeuvolError
from ..volume.volume import Volume

GRADIENT_METHODS = ("fd", "adjoint")


class Field(Protocol):
    """A scalar field in normalised units sampled at normalised coordinates.

    dims: (X, Y, Z) voxels; step sizes and the finite-difference spacing are in these voxels.
    bricks: min/max brick grid for empty-space skipping, or None.
    sample() is called from the renderer's tile threads at once: it must be thread-safe, and
    should release the GIL for its heavy work (numpy does; the asset evaluator's kernel does).
    """

    dims: tuple[int, int, int]
    bricks: BrickGrid | None

    def sample(self, u: np.ndarray) -> np.ndarray:
        """(N, 3) float32 coordinates x, y, z -> (N,) float32 normalised density."""
        ...

    def sample_with_gradient(self, u: np.ndarray, method: str = "fd") -> tuple[np.ndarray, np.ndarray]:
        """Values (N,) and d value / d u (N, 3); method "fd" or "adjoint"."""
        ...


def fd_gradient(field: Field, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central differences with one voxel per axis (h_a = 1 / N_a), the classic volume-rendering
    gradient [Lev88]: it avoids the trilinear interpolant's kinks at voxel borders, and the
    reference images use it, so an asset rendered with "fd" is compared without bias.

    All seven stencil positions go through one `sample` call so an MLP field runs one big batch.
    """
    u = np.asarray(u, dtype=np.float32)
    n = u.shape[0]
    h = (1.0 / np.asarray(field.dims, dtype=np.float32)).astype(np.float32)
    stencil = np.empty((7, n, 3), dtype=np.float32)
    stencil[:] = u
    for a in range(3):
        stencil[1 + 2 * a, :, a] += h[a]
        stencil[2 + 2 * a, :, a] -= h[a]
    v = field.sample(stencil.reshape(-1, 3)).reshape(7, n)
    grad = np.empty((n, 3), dtype=np.float32)
    for a in range(3):
        grad[:, a] = (v[1 + 2 * a] - v[2 + 2 * a]) / (2.0 * h[a])
    return v[0].copy(), grad


def check_gradient_method(method: str) -> None:
    if method not in GRADIENT_METHODS:
        raise NeuvolError(f"unknown gradient method {method!r}; choose one of {', '.join(GRADIENT_METHODS)}")


class GridField:
    """A dense grid in normalised units, sampled like a clamp-addressed, linearly filtered texture.

    values: (Z, Y, X) array already in normalised units (use `from_volume` for a `Volume`).
    """


    def __init__(self, values: np.ndarray, bricks: BrickGrid | None = None):
        v = np.ascontiguousarray(values, dtype=np.float32)
        if v.ndim != 3:
            raise NeuvolError(f"a grid field needs a 3D array, got shape {v.shape}")
        self.values = v
        self._flat = v.reshape(-1)
        z, y, x = v.shape
        self.dims = (x, y, z)
        self.bricks = bricks
        self._n = np.array(self.dims, dtype=np.float32)
        self._strides = (1, x, x * y)

    @classmethod
    def from_volume(cls, volume: Volume, brick: int | None = 8) -> "GridField":
        """Normalise by the volume's value range (0 = min, 1 = max), as the asset's output is."""
        lo, hi = volume.value_range()
        scale = 1.0 / (hi - lo) if hi > lo else 0.0
        values = (np.asarray(volume.data, dtype=np.float32) - np.float32(lo)) * np.float32(scale)
        bricks = compute_brick_grid(values, brick) if brick else None
        return cls(values, bricks)

    def _corners(self, u: np.ndarray):
        """Per axis: base offset, fraction, neighbour offset and whether the coordinate was inside."""
        u = np.asarray(u, dtype=np.float32)
        base = np.zeros(u.shape[0], dtype=np.int64)
        fr, off, inside = [], [], []
        for a in range(3):
            n = self.dims[a]
            x = u[:, a] * np.float32(n) - np.float32(0.5)
            inside.append((x >= 0) & (x <= n - 1))
            np.clip(x, 0, n - 1, out=x)
            i0 = np.minimum(np.floor(x), max(n - 2, 0))
            fr.append(x - i0)
            base += i0.astype(np.int64) * self._strides[a]
            off.append(self._strides[a] if n > 1 else 0)
        return base, fr, off, inside

    def _gather(self, base, off):
        t = self._flat.take
        ox, oy, oz = off
        return (t(base), t(base + ox), t(base + oy), t(base + ox + oy),
                t(base + oz), t(base + ox + oz), t(base + oy + oz), t(base + ox + oy + oz))

    def sample(self, u: np.ndarray) -> np.ndarray:
        base, (fx, fy, fz), off, _ = self._corners(u)
        c000, c100, c010, c110, c001, c101, c011, c111 = self._gather(base, off)
        c00 = c000 + fx * (c100 - c000)
        c10 = c010 + fx * (c110 - c010)
        c01 = c001 + fx * (c101 - c001)
        c11 = c011 + fx * (c111 - c011)
        c0 = c00 + fy * (c10 - c00)
        c1 = c01 + fy * (c11 - c01)
        return c0 + fz * (c1 - c0)

    def sample_with_gradient(self, u: np.ndarray, method: str = "fd") -> tuple[np.ndarray, np.ndarray]:
        check_gradient_method(method)
        if method == "fd":
            return fd_gradient(self, u)
        base, (fx, fy, fz), off, inside = self._corners(u)
        c000, c100, c010, c110, c001, c101, c011, c111 = self._gather(base, off)
        dx00, dx10, dx01, dx11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011
        c00 = c000 + fx * dx00
        c10 = c010 + fx * dx10
        c01 = c001 + fx * dx01
        c11 = c011 + fx * dx11
        c0 = c00 + fy * (c10 - c00)
        c1 = c01 + fy * (c11 - c01)
        value = c0 + fz * (c1 - c0)
        dx0 = dx00 + fy * (dx10 - dx00)
        dx1 = dx01 + fy * (dx11 - dx01)
        grad = np.empty((value.shape[0], 3), dtype=np.float32)
        grad[:, 0] = dx0 + fz * (dx1 - dx0)
        grad[:, 1] = (c10 - c00) + fz * ((c11 - c01) - (c10 - c00))
        grad[:, 2] = c1 - c0
        for a in range(3):
            # d x_a / d u_a = N_a where the coordinate was not clamped, 0 where it was.
            grad[:, a] *= np.where(inside[a], np.float32(self.dims[a]), np.float32(0.0))
        return value, grad
