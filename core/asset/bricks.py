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
    Python needs no scipy). In place on one copy per axis: a 1024^3 decode passes through here a
    slab at a time, and padded copies cost more than the filter."""
    out = v
    for axis in range(3):
        n = out.shape[axis]
        if n == 1:
            continue
        head = tuple(slice(0, n - 1) if a == axis else slice(None) for a in range(3))
        tail = tuple(slice(1, n) if a == axis else slice(None) for a in range(3))
        res = out.copy()
        op(res[head], out[tail], out=res[head])  # res[i] = op(v[i], v[i + 1]); the last keeps v[n - 1]
        op(res[tail], out[head], out=res[tail])  # res[i] = op(res[i], v[i - 1]); the first keeps its two
        out = res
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
    each slice once and in order: a 1024^3 field is decoded a few million voxels at a time and
    never held whole; a brick row's ranges are gathered slice by slice (the z part of the
    3x3x3 filter looks one slice back and one ahead)."""
    x, y, z = dims
    shape = brick_grid_shape(dims, brick)
    bz, by, bx = shape
    q = np.empty(shape + (2,), dtype=np.uint8)
    pad = [(0, by * brick - y), (0, bx * brick - x)]
    row = {"lo": None, "hi": None}

    def finish(k: int, lo: np.ndarray, hi: np.ndarray) -> None:
        """Slice k's filtered range joins its brick row; the row is written at its last slice."""
        row["lo"] = lo if row["lo"] is None else np.minimum(row["lo"], lo)
        row["hi"] = hi if row["hi"] is None else np.maximum(row["hi"], hi)
        if k % brick == brick - 1 or k == z - 1:
            a = np.pad(row["lo"], pad, mode="edge").reshape(by, brick, bx, brick).min(axis=(1, 3))
            b = np.pad(row["hi"], pad, mode="edge").reshape(by, brick, bx, brick).max(axis=(1, 3))
            q[k // brick, ..., 0] = np.clip(np.floor((a - margin) * 255.0), 0, 255)
            q[k // brick, ..., 1] = np.clip(np.ceil((b + margin) * 255.0), 0, 255)
            row["lo"] = row["hi"] = None

    prev = cur = None  # slices k - 1 and k, filtered in y and x; k is finished when k + 1 arrives
    k = -1
    step = max(1, (1 << 21) // (x * y))  # ~2M voxels a read
    for c in range(0, z, step):
        for s in np.asarray(read(c, min(z, c + step)), dtype=np.float32):
            nxt = (dilate(s[None], np.minimum)[0], dilate(s[None], np.maximum)[0])
            if cur is not None:
                before = prev if prev is not None else cur
                finish(k, np.minimum(np.minimum(before[0], cur[0]), nxt[0]),
                       np.maximum(np.maximum(before[1], cur[1]), nxt[1]))
            prev, cur, k = cur, nxt, k + 1
    before = prev if prev is not None else cur
    finish(k, np.minimum(before[0], cur[0]), np.maximum(before[1], cur[1]))
    return BrickGrid(q, brick)
