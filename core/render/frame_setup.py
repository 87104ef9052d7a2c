"""What every renderer (the CPU marcher, the GPU and emulated kernels) derives from a frame's
inputs the same way: the checked box matrix, the bricks a transfer function leaves empty and how
far a ray may jump from each (docs/rendering.md §7). One place, so the backends agree by
construction.
"""
from __future__ import annotations

import numpy as np

from ..asset.bricks import BrickGrid, dilate
from ..errors import NeuvolError
from .transfer import TransferFunction, max_alpha_over


def check_box(box_to_world: np.ndarray) -> np.ndarray:
    """The box-to-world matrix as float64, or a one-line error for one no renderer can use."""
    m = np.asarray(box_to_world, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise NeuvolError("box_to_world must be a finite 4x4 matrix")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise NeuvolError("box_to_world must be affine (last row 0 0 0 1)")
    if abs(np.linalg.det(m[:3, :3])) < 1e-300:
        raise NeuvolError("box_to_world is singular")
    return m


def empty_bricks(bricks: BrickGrid | None, tf: TransferFunction, settings, texture: np.ndarray) -> np.ndarray | None:
    """Bricks that cannot contribute under this TF / iso value (docs/rendering.md §7); None
    without a brick grid or with skipping off."""
    if not settings.empty_space_skipping or bricks is None:
        return None
    r = bricks.ranges()
    if settings.mode == "iso":
        return r[..., 1] < np.float32(settings.iso_value)
    return max_alpha_over(texture, r[..., 0], r[..., 1]) <= 0


def skip_distances(empty: np.ndarray | None) -> np.ndarray | None:
    """Chessboard distance (in bricks) from each empty brick to the nearest occupied one, 0 for
    occupied bricks: the radius of the empty cube a ray may jump across (core/render/wavefront.py)."""
    if empty is None:
        return None
    if empty.all():
        return np.full(empty.shape, np.iinfo(np.int32).max // 4, dtype=np.int32)
    # Grow the occupied set one chessboard step at a time (brick grids are small; numpy only,
    # so Blender's Python needs no scipy).
    dist = np.zeros(empty.shape, dtype=np.int32)
    reached = ~empty
    k = 0
    while not reached.all():
        k += 1
        grown = dilate(reached, np.logical_or)
        dist[grown & ~reached] = k
        reached = grown
    return dist
