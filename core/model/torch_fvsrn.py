"""The trainable fV-SRN network in PyTorch (docs/model.md is the definition).

Only the trainer imports this module, so torch stays a training-only dependency. The latent grid
interpolation (8 weighted texel rows per sample) has its own autograd function: `embedding_bag`
forward, and an `index_add_` backward, which profiled ~1.7x faster on the CPU than
embedding_bag's sort-based backward — the single largest cost of a training step.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .config import NetworkConfig


def fourier_matrix(cfg: NetworkConfig) -> torch.Tensor:
    """(m, 3): 2·2^(k div 3) on axis k mod 3, twice the NeRF-style frequencies (docs/model.md):
    u times it is exact in float32 (powers of two), and so is its remainder mod 2."""
    m = cfg.fourier_features
    f = torch.zeros(m, 3, dtype=torch.float32)
    for k in range(m):
        f[k, k % 3] = 2.0 * 2.0 ** (k // 3)
    return f


def trilinear_corners(u: torch.Tensor, res: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat texel indices (N, 8) and weights (N, 8) for texture-style sampling of a (Rz, Ry, Rx) grid.

    Texel i's centre is at (i + 0.5) / R; positions outside the outer centres clamp to the border.
    """
    rx, ry, rz = res
    r = torch.tensor([rx, ry, rz], dtype=u.dtype, device=u.device)
    g = (u * r - 0.5).clamp(min=torch.zeros_like(r), max=r - 1)
    i0 = g.floor().clamp(max=r - 2)
    w1 = g - i0
    i0 = i0.long()
    x0, y0, z0 = i0[:, 0], i0[:, 1], i0[:, 2]
    base = (z0 * ry + y0) * rx + x0
    offsets = torch.tensor(
        [dz * ry * rx + dy * rx + dx for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)],
        device=u.device,
    )
    idx = base[:, None] + offsets[None, :]
    wx, wy, wz = w1[:, 0:1], w1[:, 1:2], w1[:, 2:3]
    ax, ay, az = 1 - wx, 1 - wy, 1 - wz
    w = torch.cat(
        [az * ay * ax, az * ay * wx, az * wy * ax, az * wy * wx,
         wz * ay * ax, wz * ay * wx, wz * wy * ax, wz * wy * wx],
        dim=1,
    )
    return idx, w


class _LatentInterp(torch.autograd.Function):
    """sum_k w[n, k] * table[idx[n, k]] with a scatter-add backward for the table."""

    @staticmethod
    def forward(ctx, table, idx, w):
        ctx.save_for_backward(idx, w)
        ctx.saved_table = (table,)
        ctx.rows = table.shape[0]
        return nn.functional.embedding_bag(idx, table.detach(), per_sample_weights=w, mode="sum")

    @staticmethod
    def backward(ctx, grad):
        idx, w = ctx.saved_tensors
        table, = ctx.saved_table
        gtable = gw = None
        if ctx.needs_input_grad[0]:
            gtable = torch.zeros(ctx.rows, grad.shape[1], dtype=grad.dtype, device=grad.device)
            gtable.index_add_(0, idx.reshape(-1), (w[:, :, None] * grad[:, None, :]).reshape(-1, grad.shape[1]))
        if ctx.needs_input_grad[2]:  # positions need d/dw (adjoint tests, gradient losses)
            gw = (table.detach()[idx] * grad[:, None, :]).sum(2)
        return gtable, None, gw


class _SnakeFn(torch.autograd.Function):
    """a·x + sin²x with a hand-written backward, a + sin 2x: one sin per pass instead of the
    sin, pow, cos and three multiplies autograd records for the composed expression."""

    @staticmethod
    def forward(ctx, x, slope):
        ctx.save_for_backward(x)
        ctx.slope = slope
        s = torch.sin(x)
        return torch.addcmul(x * slope, s, s)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * (torch.sin(2.0 * x) + ctx.slope), None


def activation(name: str, x: torch.Tensor) -> torch.Tensor:
    if name == "snakealt":
        return _SnakeFn.apply(x, 0.5)
    if name == "snake":
        return _SnakeFn.apply(x, 1.0)
    if name == "sine":
        return torch.sin(x)
    return torch.relu(x)


class FVSRN(nn.Module):
    """fV-SRN with one latent grid per keyframe (a single grid for a static volume)."""

    def __init__(self, cfg: NetworkConfig, keyframes: int = 1):
        super().__init__()
        self.cfg = cfg
        rx, ry, rz = cfg.latent_res
        self.register_buffer("fourier", fourier_matrix(cfg))
        # Latent tables (keyframes, texels, F): small random values so every texel starts distinct.
        self.latent = nn.Parameter(torch.randn(keyframes, rz * ry * rx, cfg.latent_features) * 0.1)
        self.layers = nn.ModuleList(nn.Linear(i, o) for o, i in cfg.layer_shapes())
        for layer in self.layers:
            bound = math.sqrt(6.0 / layer.in_features)  # keeps SnakeAlt/Sine inputs well spread
            nn.init.uniform_(layer.weight, -bound, bound)
            nn.init.zeros_(layer.bias)

    def encode(self, u: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        # sin(2π f p) as sinpi(2 f p mod 2): the argument is exact at every octave, where
        # sin(2π f p) in float32 is noise above f ~ 2^12 (the 2x128 network goes to 2^20).
        angle = math.pi * torch.remainder(u @ self.fourier.T, 2.0)
        tcol = t[:, None] if t is not None else torch.zeros_like(u[:, :1])
        return torch.cat([u, tcol, torch.sin(angle), torch.cos(angle)], dim=1)

    def latent_at(self, u: torch.Tensor, key: torch.Tensor | None = None, wkey: torch.Tensor | None = None,
                  table: torch.Tensor | None = None) -> torch.Tensor:
        """Latent vectors (N, F) at u; for sequences, lerp keyframes key and key+1 with weight wkey.
        `table`: values to read instead of the parameter's (quantisation-aware training)."""
        idx, w = trilinear_corners(u, self.cfg.latent_res)
        table = (self.latent if table is None else table).reshape(-1, self.cfg.latent_features)
        texels = self.latent.shape[1]
        if key is not None:
            nxt = (key[:, None] + 1).clamp(max=self.latent.shape[0] - 1)
            idx = torch.cat([idx + key[:, None] * texels, idx + nxt * texels], 1)
            w = torch.cat([w * (1 - wkey[:, None]), w * wkey[:, None]], 1)
        return _LatentInterp.apply(table, idx, w)

    def forward(self, u: torch.Tensor, t: torch.Tensor | None = None,
                key: torch.Tensor | None = None, wkey: torch.Tensor | None = None,
                table: torch.Tensor | None = None) -> torch.Tensor:
        h = self.encode(u, t)
        if self.cfg.latent_features:
            h = torch.cat([h, self.latent_at(u, key, wkey, table)], dim=1)
        for layer in self.layers[:-1]:
            h = activation(self.cfg.activation, layer(h))
        return self.layers[-1](h)[:, 0]
