"""Where a neural volume sits: its Empty's local cube [-1, 1]^3 is the normalised box [0, 1]^3.

    box_to_world = object.matrix_world @ UNIT_TO_CUBE      (the renderer's `M`, docs/rendering.md)
    object.matrix_world = normalised_to_world @ CUBE_TO_UNIT  (when created from a volume/asset)

so the object's transform is the single source of truth once it exists, and native Volume objects
parented to it (original, decoded) follow it.
"""
from __future__ import annotations

import numpy as np

UNIT_TO_CUBE = np.array([[2.0, 0, 0, -1], [0, 2.0, 0, -1], [0, 0, 2.0, -1], [0, 0, 0, 1]])
CUBE_TO_UNIT = np.linalg.inv(UNIT_TO_CUBE)


def object_matrix(normalised_to_world: np.ndarray) -> np.ndarray:
    """matrix_world for the Empty of a volume whose box maps to the world by this matrix."""
    return np.asarray(normalised_to_world, dtype=np.float64) @ CUBE_TO_UNIT


def box_to_world(matrix_world) -> np.ndarray:
    """The renderer's box_to_world for an Empty with this matrix_world (mathutils or array)."""
    return np.array(matrix_world, dtype=np.float64) @ UNIT_TO_CUBE


def unit_index_to_world(dims: tuple[int, int, int]) -> np.ndarray:
    """index_to_world of a grid of `dims` voxels filling the normalised box [0, 1]^3.

    A VDB written with this transform shows in the box when its object carries UNIT_TO_CUBE as
    local matrix under the Empty, whatever resolution it was decoded at.
    """
    n = np.asarray(dims, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = np.diag(1.0 / n)
    m[:3, 3] = 0.5 / n
    return m


def fitted_index_to_world(dims: tuple[int, int, int], size: float, centre) -> np.ndarray:
    """Voxel-size-one data (raw, npy) scaled so its longest side is `size`, centred at `centre`."""
    n = np.asarray(dims, dtype=np.float64)
    s = float(size) / float(n.max())
    m = np.eye(4)
    m[:3, :3] *= s
    m[:3, 3] = np.asarray(centre, dtype=np.float64) - s * (n - 1.0) / 2.0
    return m
