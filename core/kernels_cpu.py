"""Compiled CPU stages (numba) of the fV-SRN forward and adjoint passes.

The layer products run in numpy's own BLAS (`h @ W`), between numba kernels for what BLAS cannot
do: the Fourier encoding, the latent-grid interpolation, the activations and the input gradient.
numba's in-kernel `np.dot` would need SciPy, which Blender's Python lacks (and SciPy releases
require newer numpy than some Blender versions ship). The numba kernels are parallel over
samples, and their sin/cos use a branch-free polynomial (|error| < 1e-6) that vectorises.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

ACT_IDS = {"snakealt": 0, "snake": 1, "sine": 2, "relu": 3}
TWO_PI = 2.0 * np.pi


@njit(inline="always", fastmath=True)
def _sin(x):
    # reduce to [-pi, pi], fold to [-pi/2, pi/2], odd Taylor polynomial of degree 11
    x = x - np.float32(TWO_PI) * np.floor(x * np.float32(1.0 / TWO_PI) + np.float32(0.5))
    hp = np.float32(np.pi / 2)
    x = np.float32(np.pi) - x if x > hp else x
    x = -np.float32(np.pi) - x if x < -hp else x
    x2 = x * x
    p = np.float32(-2.5052108e-08)
    p = p * x2 + np.float32(2.7557319e-06)
    p = p * x2 + np.float32(-1.9841270e-04)
    p = p * x2 + np.float32(8.3333333e-03)
    p = p * x2 + np.float32(-1.6666667e-01)
    return x + x * x2 * p


@njit(inline="always", fastmath=True)
def _act(a, x):
    if a == 0:
        s = _sin(x)
        return np.float32(0.5) * x + s * s
    if a == 1:
        s = _sin(x)
        return x + s * s
    if a == 2:
        return _sin(x)
    return x if x > 0 else np.float32(0.0)


@njit(inline="always", fastmath=True)
def _act_grad(a, x):
    if a == 0:
        return np.float32(0.5) + _sin(np.float32(2.0) * x)
    if a == 1:
        return np.float32(1.0) + _sin(np.float32(2.0) * x)
    if a == 2:
        return _sin(x + np.float32(np.pi / 2))
    return np.float32(1.0) if x > 0 else np.float32(0.0)


@njit(parallel=True, fastmath=True, cache=True)
def encode(u, tn, m, res, tab, tscale, toff, h):
    """Write the network input of every sample into h (N, c + F): [p, t, sin, cos, latent].

    The table may be the quantised uint8 grid (texel = toff + tscale·q): interpolating q and
    decoding afterwards is exact, and a 4x smaller table stays in cache.
    """
    n = u.shape[0]
    nfeat = tab.shape[1]
    base = 4 + 2 * m
    octaves = (m + 2) // 3
    rx, ry, rz = np.float32(res[0]), np.float32(res[1]), np.float32(res[2])
    irx, iry, irz = res[0], res[1], res[2]
    for s in prange(n):
        hs = h[s]
        hs[3] = tn
        for ax in range(3):
            p = u[s, ax]
            hs[ax] = p
            for j in range(octaves):
                k = 3 * j + ax
                if k < m:
                    # sin(2π 2^j p) = sinpi(r), r = 2^(j+1) p mod 2: exact in float32 (docs/model.md),
                    # so every octave is accurate, as in the trainer and the kernels' sincospif.
                    r = p * np.float32(2.0 ** (j + 1))
                    r = r - np.float32(2.0) * np.floor(r * np.float32(0.5))
                    a = np.float32(np.pi) * r
                    hs[4 + k] = _sin(a)
                    hs[4 + m + k] = _sin(a + np.float32(np.pi / 2))
        if nfeat == 0:
            continue
        gx = min(max(u[s, 0] * rx - np.float32(0.5), np.float32(0.0)), rx - np.float32(1.0))
        gy = min(max(u[s, 1] * ry - np.float32(0.5), np.float32(0.0)), ry - np.float32(1.0))
        gz = min(max(u[s, 2] * rz - np.float32(0.5), np.float32(0.0)), rz - np.float32(1.0))
        ix = min(np.int64(gx), irx - 2)
        iy = min(np.int64(gy), iry - 2)
        iz = min(np.int64(gz), irz - 2)
        fx, fy, fz = gx - ix, gy - iy, gz - iz
        b0 = (iz * iry + iy) * irx + ix
        z = hs[base:base + nfeat]
        z[:] = 0.0
        for k in range(8):
            dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
            w = ((fx if dx else np.float32(1.0) - fx) * (fy if dy else np.float32(1.0) - fy)
                 * (fz if dz else np.float32(1.0) - fz))
            row = tab[b0 + dz * iry * irx + dy * irx + dx]
            for f in range(nfeat):
                z[f] += w * row[f]
        for f in range(nfeat):
            z[f] = toff[f] + tscale[f] * z[f]


@njit(parallel=True, fastmath=True, cache=True)
def bias_act(x, b, act):
    """x = act(x + b) in place, row by row."""
    for s in prange(x.shape[0]):
        r = x[s]
        for o in range(r.shape[0]):
            r[o] = _act(act, r[o] + b[o])


@njit(parallel=True, fastmath=True, cache=True)
def bias_act_keep(x, b, act, pre):
    """pre = x + b; x = act(pre), for the adjoint's backward pass."""
    for s in prange(x.shape[0]):
        r, p = x[s], pre[s]
        for o in range(r.shape[0]):
            v = r[o] + b[o]
            p[o] = v
            r[o] = _act(act, v)


@njit(parallel=True, fastmath=True, cache=True)
def times_act_grad(g, pre, act):
    """g *= act'(pre) in place."""
    for s in prange(g.shape[0]):
        r, p = g[s], pre[s]
        for o in range(r.shape[0]):
            r[o] *= _act_grad(act, p[o])


@njit(parallel=True, fastmath=True, cache=True)
def input_gradient(u, g, h0, m, res, tab, tscale, grad):
    """d out / d u (N, 3) from g = d out / d input (N, c + F) and the encoded input h0: the
    position slots, the Fourier features' chain rule and the latent interpolation's weights."""
    n = u.shape[0]
    nfeat = tab.shape[1]
    base = 4 + 2 * m
    rx, ry, rz = np.float32(res[0]), np.float32(res[1]), np.float32(res[2])
    irx, iry, irz = res[0], res[1], res[2]
    for s in prange(n):
        gs, hs = g[s], h0[s]
        d = np.zeros(3, dtype=np.float32)
        for ax in range(3):
            d[ax] = gs[ax]
        for k in range(m):  # d sin(wx)/dx = w cos(wx); d cos(wx)/dx = -w sin(wx)
            freq = np.float32(TWO_PI) * np.float32(2.0 ** (k // 3))
            d[k % 3] += freq * (gs[4 + k] * hs[4 + m + k] - gs[4 + m + k] * hs[4 + k])
        if nfeat > 0:
            px, py, pz = u[s, 0] * rx - 0.5, u[s, 1] * ry - 0.5, u[s, 2] * rz - 0.5
            inx = rx if (px > 0 and px < rx - 1) else np.float32(0.0)  # clamped axes: no gradient
            iny = ry if (py > 0 and py < ry - 1) else np.float32(0.0)
            inz = rz if (pz > 0 and pz < rz - 1) else np.float32(0.0)
            gx = min(max(px, 0.0), rx - 1.0)
            gy = min(max(py, 0.0), ry - 1.0)
            gz = min(max(pz, 0.0), rz - 1.0)
            ix = min(np.int64(gx), irx - 2)
            iy = min(np.int64(gy), iry - 2)
            iz = min(np.int64(gz), irz - 2)
            fx, fy, fz = np.float32(gx - ix), np.float32(gy - iy), np.float32(gz - iz)
            b0 = (iz * iry + iy) * irx + ix
            for k in range(8):
                dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
                row = tab[b0 + dz * iry * irx + dy * irx + dx]
                val = np.float32(0.0)
                for f in range(nfeat):  # the offset drops out: corner weights sum to 1
                    val += gs[base + f] * tscale[f] * row[f]
                ax_ = fx if dx else 1 - fx
                ay_ = fy if dy else 1 - fy
                az_ = fz if dz else 1 - fz
                d[0] += val * (1.0 if dx else -1.0) * ay_ * az_ * inx
                d[1] += val * (1.0 if dy else -1.0) * ax_ * az_ * iny
                d[2] += val * (1.0 if dz else -1.0) * ax_ * ay_ * inz
        for ax in range(3):
            grad[s, ax] = d[ax]
