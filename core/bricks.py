"""Coarse min/max brick grid for empty-space skipping.

fV-SRN has no acceleration structure; we store, per brick of B³ voxels, the min and max of the
decoded field (normalised units, quantised to uint8 conservatively: floor for min, ceil for max).
Each brick's range also covers the one-voxel border shared with its neighbours, because trilinear
interpolation inside a brick reads them. A renderer may skip a brick whose whole range the transfer
function maps to zero opacity. Stored in the asset (counted in the compression ratio).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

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
    z, y, x = values.shape
    return brick_grid_from_slabs(lambda a, b: values[a:b], (x, y, z), brick, margin)


def brick_grid_from_slabs(read: Callable[[int, int], np.ndarray], dims: tuple[int, int, int],
                          brick: int = DEFAULT_BRICK, margin: float = 0.0) -> BrickGrid:
    """`compute_brick_grid` of a field read in z-slabs, `read(a, b)` giving voxels z in [a, b),
    in increasing order (a slab's first and last slices are re-read as the next one's border):
    a 1024^3 field is decoded a few million voxels at a time, never whole."""
    x, y, z = dims
    shape = brick_grid_shape(dims, brick)
    bz, by, bx = shape
    q = np.empty(shape + (2,), dtype=np.uint8)
    rows = max(1, (1 << 22) // (brick * x * y))  # brick rows per slab: ~4M voxels
    for r0 in range(0, bz, rows):
        r1 = min(bz, r0 + rows)
        a, b = r0 * brick, min(z, r1 * brick)
        ha, hb = max(0, a - 1), min(z, b + 1)
        v = np.asarray(read(ha, hb), dtype=np.float32)
        # Dilate by one voxel so each brick covers the samples trilinear filtering mixes into it.
        vmin = dilate(v, np.minimum)[a - ha:b - ha]
        vmax = dilate(v, np.maximum)[a - ha:b - ha]
        pad = [(0, (r1 - r0) * brick - (b - a)), (0, by * brick - y), (0, bx * brick - x)]
        vmin = np.pad(vmin, pad, mode="edge")
        vmax = np.pad(vmax, pad, mode="edge")
        n = r1 - r0
        lo = vmin.reshape(n, brick, by, brick, bx, brick).min(axis=(1, 3, 5))
        hi = vmax.reshape(n, brick, by, brick, bx, brick).max(axis=(1, 3, 5))
        q[r0:r1, ..., 0] = np.clip(np.floor((lo - margin) * 255.0), 0, 255)
        q[r0:r1, ..., 1] = np.clip(np.ceil((hi + margin) * 255.0), 0, 255)
    return BrickGrid(q, brick)
