"""Coarse min/max brick grid for empty-space skipping.

fV-SRN has no acceleration structure; we store, per brick of B³ voxels, the min and max of the
decoded field (normalised units, quantised to uint8 conservatively: floor for min, ceil for max).
Each brick's range also covers the one-voxel border shared with its neighbours, because trilinear
interpolation inside a brick reads them. A renderer may skip a brick whose whole range the transfer
function maps to zero opacity. Stored in the asset (counted in the compression ratio).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_BRICK = 8


@dataclass
class BrickGrid:
    """minmax: uint8 (Bz, By, Bx, 2), value/255 is normalised density; brick: voxels per brick edge."""

    minmax: np.ndarray
    brick: int

    def ranges(self) -> np.ndarray:
        """float32 (Bz, By, Bx, 2) in normalised units."""
        return self.minmax.astype(np.float32) / 255.0


def brick_grid_shape(dims: tuple[int, int, int], brick: int = DEFAULT_BRICK) -> tuple[int, int, int]:
    """(Bz, By, Bx) for a volume of dims (X, Y, Z)."""
    x, y, z = dims
    return (-(-z // brick), -(-y // brick), -(-x // brick))


def brick_grid_bytes(dims: tuple[int, int, int], brick: int = DEFAULT_BRICK) -> int:
    bz, by, bx = brick_grid_shape(dims, brick)
    return bz * by * bx * 2


def dilate(v: np.ndarray, op) -> np.ndarray:
    """3x3x3 min or max (or logical or) filter with edge clamping, one axis at a time (numpy only, so Blender's
    Python needs no scipy)."""
    out = v
    for axis in range(3):
        p = np.pad(out, [(1, 1) if a == axis else (0, 0) for a in range(3)], mode="edge")
        n = out.shape[axis]
        take = lambda start: np.take(p, np.arange(start, start + n), axis=axis)
        out = op(op(take(0), take(1)), take(2))
    return out


def compute_brick_grid(values: np.ndarray, brick: int = DEFAULT_BRICK, margin: float = 0.0) -> BrickGrid:
    """Brick ranges of a normalised (Z, Y, X) field sampled at voxel centres.

    margin widens every range: a trilinear grid never leaves the range of its samples, but a
    network can overshoot between the voxel centres it was decoded at.
    """
    v = np.asarray(values, dtype=np.float32)
    # Dilate by one voxel so each brick covers the samples trilinear filtering mixes into it.
    vmin = dilate(v, np.minimum)
    vmax = dilate(v, np.maximum)
    shape = brick_grid_shape((v.shape[2], v.shape[1], v.shape[0]), brick)
    pad = [(0, s * brick - n) for s, n in zip(shape, v.shape)]
    vmin = np.pad(vmin, pad, mode="edge")
    vmax = np.pad(vmax, pad, mode="edge")
    bz, by, bx = shape
    lo = vmin.reshape(bz, brick, by, brick, bx, brick).min(axis=(1, 3, 5))
    hi = vmax.reshape(bz, brick, by, brick, bx, brick).max(axis=(1, 3, 5))
    q = np.empty(shape + (2,), dtype=np.uint8)
    q[..., 0] = np.clip(np.floor((lo - margin) * 255.0), 0, 255)
    q[..., 1] = np.clip(np.ceil((hi + margin) * 255.0), 0, 255)
    return BrickGrid(q, brick)
