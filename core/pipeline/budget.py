"""Meeting a size budget the paper's way: by choosing the latent grid resolution.

Everything in the file counts (prefix, header, weights, grids, brick grid), because the ratio we
report is source voxel bytes over the whole asset file. The grid keeps the volume's aspect ratio
so anisotropic volumes (e.g. 256×256×128) spend texels where the voxels are.
"""
from __future__ import annotations

from dataclasses import replace

from ..asset.bricks import brick_grid_bytes
from ..errors import NeuvolError
from ..model.config import NetworkConfig

# Prefix + compressed JSON header: measured 0.7-0.8 KB with full training statistics.
HEADER_RESERVE = 1024
# The empty-space-skipping brick grid may take this share of a budget; bricks grow until it fits.
BRICK_SHARE = 0.03
BRICK_SIZES = (8, 16, 32, 64)


def choose_brick(dims: tuple[int, int, int], max_bytes: int | None) -> int:
    """Smallest brick edge whose min/max grid stays within BRICK_SHARE of the budget."""
    if max_bytes is None:
        return BRICK_SIZES[0]
    for b in BRICK_SIZES:
        if brick_grid_bytes(dims, b) <= BRICK_SHARE * max_bytes:
            return b
    return BRICK_SIZES[-1]


# A coded grid's own overhead per channel: its frequency table (a few dozen levels, zlib'd),
# the rANS stream's final word and its share of the section's entry in the header.
CODED_CHANNEL_BYTES = 48


def fixed_bytes(base: NetworkConfig, dims: tuple[int, int, int], brick: int, keyframes: int = 1,
                coded: bool = False) -> int:
    """Everything but the latent values themselves: header, weights, per-channel ranges (and
    coding overhead), brick grid (counted uncoded: coding only shrinks it)."""
    per_channel = 8 + (CODED_CHANNEL_BYTES if coded else 0)
    return (HEADER_RESERVE + 2 * base.parameter_count() + keyframes * base.latent_features * per_channel
            + brick_grid_bytes(dims, brick))


def fit_latent_res(base: NetworkConfig, dims: tuple[int, int, int], max_bytes: int, brick: int,
                   keyframes: int = 1, source: str = "", bits_per_value: float | None = None) -> NetworkConfig:
    """The largest aspect-preserving latent grid for which the whole asset fits max_bytes:
    with a byte per latent value, or, for a grid trained with a rate term, at the mean coded
    `bits_per_value` its training is steered to."""
    coded = bits_per_value is not None
    fixed = fixed_bytes(base, dims, brick, keyframes, coded)
    bytes_per_value = bits_per_value / 8 if coded else 1
    per_texel = keyframes * base.latent_features * bytes_per_value
    budget = max_bytes - fixed
    where = f"{source}: " if source else ""
    if per_texel == 0:
        if budget < 0:
            raise NeuvolError(f"{where}the network alone needs {fixed} bytes, more than the budget of {max_bytes}")
        return base
    if budget < per_texel * 8:
        need = int(fixed + per_texel * 8 + 0.999)
        raise NeuvolError(
            f"{where}budget of {max_bytes} bytes is too small: the smallest asset for this network is "
            f"{need} bytes; lower --ratio or use a smaller network")
    x, y, z = dims
    texels = int(budget // per_texel)

    def res_for(scale: float) -> tuple[int, int, int]:
        return tuple(max(2, min(n, int(n * scale))) for n in (x, y, z))

    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = (lo + hi) / 2
        r = res_for(mid)
        if r[0] * r[1] * r[2] <= texels:
            lo = mid
        else:
            hi = mid
    res = list(res_for(lo))
    # Spend what is left one axis step at a time, smallest relative resolution first.
    while True:
        order = sorted(range(3), key=lambda a: res[a] / dims[a])
        for a in order:
            trial = res.copy()
            trial[a] += 1
            if trial[a] <= dims[a] and trial[0] * trial[1] * trial[2] <= texels:
                res = trial
                break
        else:
            break
    return replace(base, latent_res=tuple(res))
