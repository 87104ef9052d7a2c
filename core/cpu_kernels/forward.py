"""The fV-SRN forward and adjoint passes on the CPU: one fused numba kernel (`forward`).

Samples go through in tiles of T, the vector dimension of every stage: the Fourier encoding and
latent interpolation write a (width, T) tile, each layer multiplies it by its weights four
outputs at a time (`simd.dense4`: each input row loaded once for four, the accumulators in
registers) and applies its activation in place, so hidden states never leave the cache and
nothing is allocated per layer. numba's own `np.dot` would need SciPy, which Blender's Python
lacks; these loops need nothing but numba. The kernel runs on its caller's thread without the
GIL (core/evaluation/evaluator.py spreads calls over the cores); sin/cos use a branch-free polynomial
(|error| < 1e-6) that vectorises.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .simd import BLOCK, T, corner_dots16, corners16, dense1, dense4, sine_rows, snake_rows

ACT_IDS = {"snakealt": 0, "snake": 1, "sine": 2, "relu": 3}
TWO_PI = 2.0 * np.pi


def layer_layout(shapes: list[tuple[int, int]]) -> np.ndarray:
    """The kernels' (L, 4) layout of the layers' (out, in) shapes, output layer last: out, in,
    offset of the matrix in the packed weights (and of its transpose), offset of the biases."""
    sizes = [o * i for o, i in shapes]
    return np.array([(o, i, sum(sizes[:k]), sum(s[0] for s in shapes[:k])) for k, (o, i) in enumerate(shapes)],
                    dtype=np.int64)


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
def _encode_tile(u, s0, n, tn, m, res, tab, tscale, toff, h):
    """The network input of samples s0 .. s0 + T into h (width, T): [p, t, sin, cos, latent].

    The table may be the quantised uint8 grid (texel = toff + tscale·q): interpolating q and
    decoding afterwards is exact, and a 4x smaller table stays in cache. Past n the last sample
    repeats (its results are not written).
    """
    nfeat = tab.shape[1]
    base = 4 + 2 * m
    rx, ry, rz = np.float32(res[0]), np.float32(res[1]), np.float32(res[2])
    irx, iry = res[0], res[1]
    for t in range(T):
        s = min(s0 + t, n - 1)
        h[0, t], h[1, t], h[2, t], h[3, t] = u[s, 0], u[s, 1], u[s, 2], tn
    # Rows are views indexed by loop counters: a computed row index (4 + k) makes numba check it
    # for negative wrap-around in every lane, which keeps LLVM from vectorising the loop.
    sines, cosines = h[4:4 + m], h[4 + m:4 + 2 * m]
    for k in range(m):  # feature k: axis k % 3, octave k // 3; one lane loop each, so it vectorises
        octave = np.float32(1 << (k // 3 + 1))
        p, sk, ck = h[k % 3], sines[k], cosines[k]
        for t in range(T):
            # sin(2π 2^j p) = sinpi(r), r = 2^(j+1) p mod 2: exact in float32 (docs/model.md),
            # so every octave is accurate, as in the trainer and the kernels' sincospif.
            r = p[t] * octave
            r = r - np.float32(2.0) * np.floor(r * np.float32(0.5))
            a = np.float32(np.pi) * r
            sk[t] = _sin(a)
            ck[t] = _sin(a + np.float32(np.pi / 2))
    if nfeat == 0:
        return
    latent = h[base:base + nfeat]
    z = np.empty(nfeat, np.float32)  # one sample's features, contiguous while the 8 corners add up
    rows = np.empty(8, np.int64)
    weights = np.empty(8, np.float32)
    for t in range(T):
        s = min(s0 + t, n - 1)
        gx = min(max(u[s, 0] * rx - np.float32(0.5), np.float32(0.0)), rx - np.float32(1.0))
        gy = min(max(u[s, 1] * ry - np.float32(0.5), np.float32(0.0)), ry - np.float32(1.0))
        gz = min(max(u[s, 2] * rz - np.float32(0.5), np.float32(0.0)), rz - np.float32(1.0))
        ix = min(np.int64(gx), irx - 2)
        iy = min(np.int64(gy), iry - 2)
        iz = min(np.int64(gz), res[2] - 2)
        fx, fy, fz = gx - np.float32(ix), gy - np.float32(iy), gz - np.float32(iz)  # not int64: float64
        b0 = (iz * iry + iy) * irx + ix
        for k in range(8):
            dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
            weights[k] = ((fx if dx else np.float32(1.0) - fx) * (fy if dy else np.float32(1.0) - fy)
                          * (fz if dz else np.float32(1.0) - fz))
            rows[k] = b0 + dz * iry * irx + dy * irx + dx
        f = 0
        while f + 16 <= nfeat:  # 16 features per vector, the rest one by one
            corners16(tab, rows, weights, f, z)
            f += 16
        for g in range(f, nfeat):
            acc = np.float32(0.0)
            for k in range(8):
                acc += weights[k] * tab[rows[k], g]
            z[g] = acc
        for g in range(nfeat):
            latent[g, t] = toff[g] + tscale[g] * z[g]


@njit(inline="always", fastmath=True)
def _matmul(w, off, nout, nin, x, y):
    """y[o, :] = sum_i W[o, i] x[i, :] for a row-major (nout, nin) matrix at w[off:]: four rows
    at a time in the SIMD micro-kernel, the rest (the output layer's one row) one at a time."""
    o = 0
    while o + BLOCK <= nout:
        dense4(x, w, off, nin, y, o)
        o += BLOCK
    while o < nout:
        dense1(x, w, off, nin, y, o)
        o += 1


@njit(inline="always", fastmath=True)
def _bias_act(y, b, off, nout, act, pre, keep):
    """y = act(y + b) over a tile; with keep, pre = y + b (the adjoint needs it). The activation
    is chosen outside the lane loops so each loop vectorises; without keep, snake and sine run
    16 lanes at a time (simd.snake_rows)."""
    if not keep and act <= 2:
        if act == 2:
            sine_rows(y, y, b, off, nout, T, np.float32(0.0))
        else:
            snake_rows(y, y, b, off, nout, T, np.float32(0.5) if act == 0 else np.float32(1.0))
        return
    for o in range(nout):
        bo = b[off + o]
        if keep:
            for t in range(T):
                pre[o, t] = y[o, t] + bo
        if act == 0:
            for t in range(T):
                v = y[o, t] + bo
                sv = _sin(v)
                y[o, t] = np.float32(0.5) * v + sv * sv
        elif act == 1:
            for t in range(T):
                v = y[o, t] + bo
                sv = _sin(v)
                y[o, t] = v + sv * sv
        elif act == 2:
            for t in range(T):
                y[o, t] = _sin(y[o, t] + bo)
        else:
            for t in range(T):
                v = y[o, t] + bo
                y[o, t] = v if v > 0 else np.float32(0.0)


@njit(inline="always", fastmath=True)
def _times_act_grad(g, pre, nout, act):
    """g *= act'(pre) over a tile."""
    for o in range(nout):
        if act == 0:
            for t in range(T):
                g[o, t] *= np.float32(0.5) + _sin(np.float32(2.0) * pre[o, t])
        elif act == 1:
            for t in range(T):
                g[o, t] *= np.float32(1.0) + _sin(np.float32(2.0) * pre[o, t])
        elif act == 2:
            for t in range(T):
                g[o, t] *= _sin(pre[o, t] + np.float32(np.pi / 2))
        else:
            for t in range(T):
                g[o, t] = g[o, t] if pre[o, t] > 0 else np.float32(0.0)


@njit(inline="always", fastmath=True)
def _input_gradient(u, s, t, g, h0, m, res, tab, tscale, grad, gz, rows, dots):
    """d out / d u of sample s (lane t) from g = d out / d input (width, T) and the encoded input
    h0: the position slots, the Fourier features' chain rule and the latent interpolation's
    weights. gz (F,), rows (8,), dots (8,): scratch."""
    nfeat = tab.shape[1]
    base = 4 + 2 * m
    rx, ry, rz = np.float32(res[0]), np.float32(res[1]), np.float32(res[2])
    irx, iry, irz = res[0], res[1], res[2]
    d0, d1, d2 = g[0, t], g[1, t], g[2, t]
    for k in range(m):  # d sin(wx)/dx = w cos(wx); d cos(wx)/dx = -w sin(wx)
        freq = np.float32(TWO_PI) * np.float32(2.0 ** (k // 3))
        v = freq * (g[4 + k, t] * h0[4 + m + k, t] - g[4 + m + k, t] * h0[4 + k, t])
        if k % 3 == 0:
            d0 += v
        elif k % 3 == 1:
            d1 += v
        else:
            d2 += v
    if nfeat > 0:
        px, py, pz = u[s, 0] * rx - 0.5, u[s, 1] * ry - 0.5, u[s, 2] * rz - 0.5
        inx = rx if (px > 0 and px < rx - 1) else np.float32(0.0)  # clamped axes: no gradient
        iny = ry if (py > 0 and py < ry - 1) else np.float32(0.0)
        inz = rz if (pz > 0 and pz < rz - 1) else np.float32(0.0)
        gx = min(max(px, 0.0), rx - 1.0)
        gy = min(max(py, 0.0), ry - 1.0)
        gz_ = min(max(pz, 0.0), rz - 1.0)
        ix = min(np.int64(gx), irx - 2)
        iy = min(np.int64(gy), iry - 2)
        iz = min(np.int64(gz_), irz - 2)
        fx, fy, fz = np.float32(gx - ix), np.float32(gy - iy), np.float32(gz_ - iz)
        b0 = (iz * iry + iy) * irx + ix
        for f in range(nfeat):  # the offset drops out: corner weights sum to 1
            gz[f] = g[base + f, t] * tscale[f]
        for k in range(8):
            rows[k] = b0 + ((k >> 2) & 1) * iry * irx + ((k >> 1) & 1) * irx + (k & 1)
            dots[k] = 0.0
        f = 0
        while f + 16 <= nfeat:
            corner_dots16(tab, rows, gz, f, dots)
            f += 16
        for k in range(8):
            for h in range(f, nfeat):
                dots[k] += gz[h] * tab[rows[k], h]
        for k in range(8):
            dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
            val = dots[k]
            ax_ = fx if dx else 1 - fx
            ay_ = fy if dy else 1 - fy
            az_ = fz if dz else 1 - fz
            d0 += val * (1.0 if dx else -1.0) * ay_ * az_ * inx
            d1 += val * (1.0 if dy else -1.0) * ax_ * az_ * iny
            d2 += val * (1.0 if dz else -1.0) * ax_ * ay_ * inz
    grad[s, 0], grad[s, 1], grad[s, 2] = d0, d1, d2


@njit(fastmath=True, cache=True, nogil=True)
def encode(u, tn, m, res, tab, tscale, toff, h):
    """The network input of every sample into h (N, width): the first stage of `forward` alone."""
    n = u.shape[0]
    width = h.shape[1]
    x = np.empty((width, T), np.float32)
    for tile in range((n + T - 1) // T):
        _encode_tile(u, tile * T, n, tn, m, res, tab, tscale, toff, x)
        for t in range(min(T, n - tile * T)):
            for i in range(width):
                h[tile * T + t, i] = x[i, t]


@njit(fastmath=True, cache=True, nogil=True)
def forward(u, tn, m, res, tab, tscale, toff, w, wt, b, layout, act, out, grad, with_grad):
    """The whole network for every sample, fused per tile of T samples: encode, the layers with
    their activations (hidden states in two small tile buffers, never in memory per layer), the
    output; with_grad adds the adjoint: the backward pass through the transposed layers and the
    input gradient into grad (N, 3).

    w / wt: every layer's (out, in) / (in, out) matrix row-major, one after the other;
    layout (L, 4): out, in, offset into w and wt, offset into b. out: (N,) unclamped outputs.

    It runs on the calling thread without the GIL: callers spread work over the cores with
    threads of their own (the evaluator's pool, the renderer's tile workers). One serial kernel
    rather than a numba-parallel one compiles in half the time, and numba's parallel kernels
    must not be entered from two threads at once.
    """
    n = u.shape[0]
    nl = layout.shape[0]
    width = 0
    for li in range(nl):
        width = max(width, layout[li, 0], layout[li, 1])
    ntiles = (n + T - 1) // T
    x = np.empty((width, T), np.float32)
    y = np.empty((width, T), np.float32)
    h0 = np.empty((width, T), np.float32)
    pre = np.empty((max(nl - 1, 1), width, T), np.float32)
    gz, rows, dots = np.empty(max(tab.shape[1], 1), np.float32), np.empty(8, np.int64), np.empty(8, np.float32)
    for tile in range(ntiles):
        s0 = tile * T
        _encode_tile(u, s0, n, tn, m, res, tab, tscale, toff, x)
        if with_grad:
            h0[:, :] = x
        for li in range(nl):
            nout, nin, woff, boff = layout[li, 0], layout[li, 1], layout[li, 2], layout[li, 3]
            _matmul(w, woff, nout, nin, x, y)
            if li < nl - 1:
                _bias_act(y, b, boff, nout, act, pre[li], with_grad)
            else:
                for t in range(T):
                    y[0, t] += b[boff]
            x, y = y, x
        for t in range(T):
            if s0 + t < n:
                out[s0 + t] = x[0, t]
        if not with_grad:
            continue
        # d out / d h of the last hidden layer is the output row; then back through the layers.
        last = nl - 1
        for i in range(layout[last, 1]):
            wv = w[layout[last, 2] + i]
            for t in range(T):
                x[i, t] = wv
        for li in range(nl - 2, -1, -1):
            nout, nin, woff = layout[li, 0], layout[li, 1], layout[li, 2]
            _times_act_grad(x, pre[li], nout, act)
            _matmul(wt, woff, nin, nout, x, y)
            x, y = y, x
        for t in range(T):
            if s0 + t < n:
                _input_gradient(u, s0 + t, t, x, h0, m, res, tab, tscale, grad, gz, rows, dots)
