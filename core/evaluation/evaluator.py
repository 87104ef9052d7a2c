"""Forward (and adjoint) pass of a quantised fV-SRN asset on the CPU: decode, point sampling and
the CPU renderer all go through here, so none of them needs torch.

One fused numba kernel (`core/cpu_kernels/forward.py`) runs the whole network per tile of samples,
forward and adjoint. This module packs the float32 weights and latent tables once per asset and
handles time.
"""
from __future__ import annotations

import numpy as np

from ..asset.format import Asset
from ..cpu_kernels import forward
from ..errors import NeuvolError
from ..render.field import fd_gradient
from ..util.threads import pool


PIECE = 1 << 16  # samples per pool task: long enough to amortise the hand-off, short enough to balance

class Evaluator:
    """Evaluates an asset's network at arbitrary normalised positions (and times)."""

    def __init__(self, asset: Asset, parallel: bool = True):
        """parallel: spread each call over every core; False runs on the calling thread (without
        the GIL), for callers with threads of their own (the renderer)."""
        self.asset = asset
        self.parallel = parallel
        cfg = asset.config
        self.cfg = cfg
        # Every layer's (out, in) matrix and its transpose (the adjoint's), one after the other;
        # layout rows: out, in, offset into both, offset into the biases.
        shapes = cfg.layer_shapes()
        self.w = np.concatenate([np.asarray(w, np.float32).ravel() for w in asset.weights])
        self.wt = np.concatenate([np.asarray(w, np.float32).T.ravel() for w in asset.weights])
        self.b = np.concatenate([np.asarray(b, np.float32).ravel() for b in asset.biases])
        self.layout = forward.layer_layout(shapes)
        # Latent tables (texels, F): the quantised bytes themselves (decoded after interpolation,
        # like the CUDA texture path), and float copies only to blend keyframes in time.
        f = cfg.latent_features
        self.q_tables = [np.ascontiguousarray(g.q.reshape(f, -1).T) if f else np.zeros((1, 0), np.uint8)
                         for g in asset.grids]
        self.scales = [((g.hi - g.lo) / 255.0).astype(np.float32) for g in asset.grids]
        self.offsets = [np.asarray(g.lo, np.float32) for g in asset.grids]
        self._ones = np.ones(f, np.float32)
        self._zeros = np.zeros(f, np.float32)
        self.res = np.array(cfg.latent_res, dtype=np.int64)
        self.act = forward.ACT_IDS[cfg.activation]
        self._blend: tuple | None = None

    def _table(self, a: int, b: int, wb: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(table, scale, offset) at a time: keyframe a's bytes, or a and b blended once per call."""
        if wb in (0.0, 1.0):  # exactly on a keyframe: its own bytes, bit-identical to a single grid
            k = a if wb == 0.0 else b
            return self.q_tables[k], self.scales[k], self.offsets[k]
        key = (a, b, wb)
        cached = self._blend  # (key, table), replaced as one: renderer threads read it at once
        if cached is None or cached[0] != key:
            deq = [q * sc + of for q, sc, of in ((self.q_tables[k], self.scales[k], self.offsets[k]) for k in (a, b))]
            cached = (key, ((1 - np.float32(wb)) * deq[0] + np.float32(wb) * deq[1]).astype(np.float32))
            self._blend = cached
        return cached[1], self._ones, self._zeros

    def _inputs(self, u: np.ndarray, time: float | None):
        a, b, wb, tn = self.asset.time_weights(time)
        u = np.ascontiguousarray(u, dtype=np.float32).reshape(-1, 3)
        return u, np.float32(tn), self._table(a, b, wb)

    def encode(self, u: np.ndarray, time: float | None = None) -> np.ndarray:
        """What the first layer sees at u (N, 3): (N, input width) [p, t, sin, cos, latent]."""
        u, tn, (tab, scale, off) = self._inputs(u, time)
        h = np.empty((u.shape[0], self.cfg.input_width), dtype=np.float32)
        forward.encode(u, tn, self.cfg.fourier_features, self.res, tab, scale, off, h)
        return h

    def _run(self, u: np.ndarray, time: float | None, with_grad: bool) -> tuple[np.ndarray, np.ndarray]:
        u, tn, (tab, scale, off) = self._inputs(u, time)
        out = np.empty(u.shape[0], dtype=np.float32)
        grad = np.empty((u.shape[0] if with_grad else 0, 3), dtype=np.float32)
        n = u.shape[0]

        def run(a: int, b: int) -> None:
            forward.forward(u[a:b], tn, self.cfg.fourier_features, self.res, tab, scale, off, self.w, self.wt,
                                self.b, self.layout, self.act, out[a:b], grad[a:b] if with_grad else grad,
                                with_grad)

        if not self.parallel or n <= PIECE:
            if n:
                run(0, n)
        else:
            for f in [pool().submit(run, a, min(a + PIECE, n)) for a in range(0, n, PIECE)]:
                f.result()
        return out, grad

    def sample_raw(self, u: np.ndarray, time: float | None = None) -> np.ndarray:
        """Unclamped network output (normalised units) at positions u (N, 3) in [0, 1]^3."""
        return self._run(u, time, False)[0]

    def sample(self, u: np.ndarray, time: float | None = None) -> np.ndarray:
        """Normalised density in [0, 1] at u (N, 3)."""
        return np.clip(self.sample_raw(u, time), 0.0, 1.0)

    def sample_with_gradient(self, u: np.ndarray, time: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Values (N,) in [0, 1] and the analytic gradient d value / d u (N, 3) by the adjoint
        method: one backward pass through the MLP and the latent interpolation. The gradient is
        that of the unclamped network output, so shading stays defined where values clip."""
        out, grad = self._run(u, time, True)
        return np.clip(out, 0.0, 1.0), grad


def voxel_centres(dims: tuple[int, int, int], z_slice: slice | None = None) -> np.ndarray:
    """(N, 3) normalised voxel-centre positions in (Z, Y, X) memory order (x fastest)."""
    x, y, z = dims
    zs = (np.arange(z, dtype=np.float32) + 0.5) / z
    if z_slice is not None:
        zs = zs[z_slice]
    ys = (np.arange(y, dtype=np.float32) + 0.5) / y
    xs = (np.arange(x, dtype=np.float32) + 0.5) / x
    grid = np.empty((len(zs), y, x, 3), dtype=np.float32)
    grid[..., 0] = xs[None, None, :]
    grid[..., 1] = ys[None, :, None]
    grid[..., 2] = zs[:, None, None]
    return grid.reshape(-1, 3)


def decode_normalised(asset: Asset, dims: tuple[int, int, int] | None = None, time: float | None = None,
                      sampler=None) -> np.ndarray:
    """float32 (Z, Y, X) normalised [0, 1] field at voxel centres of `dims` (default: source dims).
    `sampler` (anything with `sample(u, time)`, e.g. core/backends.PointSampler) replaces the CPU
    evaluator; pass one when decoding many frames so it is built once."""
    dims = tuple(int(d) for d in (dims or asset.dims))
    if len(dims) != 3 or min(dims) < 1 or np.prod(dims, dtype=np.int64) > 2**31:
        raise NeuvolError(f"decode resolution {dims} is not a valid (X, Y, Z) size")
    ev = sampler if sampler is not None else Evaluator(asset)
    x, y, z = dims
    out = np.empty((z, y, x), dtype=np.float32)
    per = max(1, (1 << 21) // (x * y))  # slabs of ~2M samples bound the memory
    for z0 in range(0, z, per):
        sl = slice(z0, min(z, z0 + per))
        out[sl] = ev.sample(voxel_centres(dims, sl), time).reshape(-1, y, x)
    return out


def decode(asset: Asset, dims: tuple[int, int, int] | None = None, time: float | None = None,
           sampler=None) -> np.ndarray:
    """float32 (Z, Y, X) in the source's units."""
    lo, hi = asset.value_range
    return decode_normalised(asset, dims, time, sampler) * np.float32(hi - lo) + np.float32(lo)


class AssetField:
    """The renderer's Field protocol (core/render/field.py) over an asset at one time."""

    def __init__(self, asset: Asset, time: float | None = None):
        self.asset = asset
        self.time = time
        self.dims = tuple(asset.dims)
        self.bricks = asset.bricks if len(asset.keyframes) == 1 else None
        self.evaluator = Evaluator(asset, parallel=False)  # the renderer's tile threads share the cores

    def sample(self, u: np.ndarray) -> np.ndarray:
        return self.evaluator.sample(u, self.time)

    def sample_with_gradient(self, u: np.ndarray, method: str = "fd") -> tuple[np.ndarray, np.ndarray]:
        if method == "adjoint":
            return self.evaluator.sample_with_gradient(u, self.time)
        if method != "fd":
            raise NeuvolError(f"unknown gradient method {method!r}; choose fd or adjoint")
        return fd_gradient(self, u)
