"""The in-memory volume every part of neuvol exchanges.

A `Volume` is a dense scalar field on a regular grid plus where it sits in the world. Arrays are
numpy (Z, Y, X), x fastest, so raw files map 1:1 without a transpose; index space is (i, j, k) =
(x, y, z) with voxel centres at integer indices, as OpenVDB counts them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


DEFAULT_GRID = "density"
"""The grid a volume is read from and written as when none is named: what Blender's smoke caches
and Volume objects call their density, so what we write shows as Blender's own."""


@dataclass
class Volume:
    """A dense scalar volume.

    data: (Z, Y, X) array in the source dtype (uint8, uint16, int16, float32, float64).
    index_to_world: 4x4 matrix (column vectors) taking voxel index coordinates (i, j, k, 1),
        voxel centres at integers, to world coordinates. Identity means voxel size 1 with voxel
        (0, 0, 0)'s centre at the origin.
    source: file the volume came from ('' when made in memory), for error messages and the asset.
    grid_name: VDB grid name or a descriptive name for other formats.
    """

    data: np.ndarray
    index_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = ""
    grid_name: str = DEFAULT_GRID

    @property
    def dims(self) -> tuple[int, int, int]:
        """(X, Y, Z): voxel counts in x, y, z order."""
        z, y, x = self.data.shape
        return (x, y, z)

    @property
    def voxel_size(self) -> np.ndarray:
        """Length of the index axes in world units (x, y, z)."""
        return np.linalg.norm(np.asarray(self.index_to_world)[:3, :3], axis=0)

    @property
    def nbytes(self) -> int:
        """Voxel bytes in the source dtype: the numerator of every compression ratio we report."""
        return int(self.data.nbytes)

    def value_range(self) -> tuple[float, float]:
        """(min, max) of the data as floats."""
        return float(self.data.min()), float(self.data.max())

    def normalised_to_world(self) -> np.ndarray:
        """4x4 matrix from normalised [0, 1]^3 box coordinates (x, y, z) to world."""
        return normalised_to_world(self.dims, self.index_to_world)


def normalised_to_world(dims: tuple[int, int, int], index_to_world: np.ndarray) -> np.ndarray:
    """4x4 matrix from the normalised box [0, 1]^3 of a `dims` grid to world (no voxels needed).

    Normalised u maps to index coordinates u * N - 0.5 (voxel centres at (i + .5) / N).
    """
    n = np.array(dims, dtype=np.float64)
    u_to_index = np.eye(4)
    u_to_index[:3, :3] = np.diag(n)
    u_to_index[:3, 3] = -0.5
    return np.asarray(index_to_world, dtype=np.float64) @ u_to_index
