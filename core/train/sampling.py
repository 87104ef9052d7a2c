"""Where the trainer draws its positions: uniformly, proportional to density, or adaptively
proportional to the current error (paper sec. 5.4), always mixed with a uniform share so no
region is forgotten.

Non-uniform sampling picks coarse cells by inverse-CDF lookup (searchsorted on the cumulative
weights — much faster than multinomial for millions of draws) and then a uniform point inside the
cell.
"""
from __future__ import annotations

import torch

UNIFORM_SHARE = 0.25


class CellSampler:
    """Draws normalised positions (N, 3) from per-cell weights on a (Cz, Cy, Cx) grid."""

    def __init__(self, cells: tuple[int, int, int], generator: torch.Generator):
        self.cells = cells  # (Cz, Cy, Cx)
        self.gen = generator
        self.cdf: torch.Tensor | None = None

    def set_weights(self, weights: torch.Tensor | None) -> None:
        if weights is None:
            self.cdf = None
            return
        w = weights.flatten().double().clamp(min=0)
        w = w / w.sum().clamp(min=1e-30)
        w = (1 - UNIFORM_SHARE) * w + UNIFORM_SHARE / w.numel()
        self.cdf = torch.cumsum(w, 0).float()
        self.cdf[-1] = 1.0

    def draw(self, n: int) -> torch.Tensor:
        u = torch.rand(n, 3, generator=self.gen)
        if self.cdf is None:
            return u
        cz, cy, cx = self.cells
        cell = torch.searchsorted(self.cdf, torch.rand(n, generator=self.gen)).clamp(max=self.cdf.numel() - 1)
        iz = torch.div(cell, cy * cx, rounding_mode="floor")
        iy = torch.div(cell, cx, rounding_mode="floor") % cy
        ix = cell % cx
        idx = torch.stack([ix, iy, iz], 1).float()
        size = torch.tensor([cx, cy, cz], dtype=torch.float32)
        return (idx + u) / size


def coarse_cells(dims: tuple[int, int, int], target: int = 64) -> tuple[int, int, int]:
    """(Cz, Cy, Cx) error/density grid: at most `target` cells per axis, never finer than voxels."""
    x, y, z = dims
    return (min(z, target), min(y, target), min(x, target))


def density_weights(volume: torch.Tensor, cells: tuple[int, int, int],
                    value_range: tuple[float, float] = (0.0, 1.0)) -> torch.Tensor:
    """Mean normalised density per coarse cell of a (Z, Y, X) tensor, or of the frames of a
    (T, Z, Y, X) one, in any dtype. One row of cells at a time, so a large uint8 volume is never
    converted to float32 whole (pooling is separable: z first, then y and x)."""
    v = volume if volume.dim() == 4 else volume[None]
    z = v.shape[1]
    cz = cells[0]
    rows = []
    for i in range(cz):
        a, b = (i * z) // cz, -((-(i + 1) * z) // cz)  # adaptive pooling's window along z
        slab = v[:, a:b].float().mean(dim=(0, 1))
        rows.append(torch.nn.functional.adaptive_avg_pool2d(slab[None, None], cells[1:])[0, 0])
    pooled = torch.stack(rows)
    lo, hi = value_range
    return pooled if (lo, hi) == (0.0, 1.0) else (pooled - lo) / (hi - lo)
