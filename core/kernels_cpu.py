"""Compiled CPU kernels (numba) for the fV-SRN forward and adjoint passes.

numpy alone reached ~0.6 M samples/s for the default network on 2 cores: every layer, activation
and interpolation step is a separate pass over memory. These kernels fuse the whole network per
block of samples (structure-of-arrays, so the inner loops over samples vectorise) and run blocks
in parallel threads. sin/cos use a branch-free polynomial (|error| < 1e-6) that vectorises, where
libm calls would not.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

BLOCK = 256
ACT_IDS = {"snakealt": 0, "snake": 1, "sine": 2, "relu": 3}
TWO_PI = 2.0 * np.pi


@njit(inline="always", fastmath=True)
def _sin(x):
    # reduce to [-pi, pi], then fold to [-pi/2, pi/2] and use an odd Taylor polynomial (deg 11)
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


@njit(inline="always", fastmath=True)
def _encode_block(u, s0, nb, tn, m, octaves, res, tab, tscale, toff, h, z, cidx, cw, cf):
    """Fill h[:c+F, :nb] with the network input of samples s0..s0+nb; keep corner data for adjoint.

    Structure of arrays throughout: every loop over s runs over contiguous rows, so it vectorises;
    only the latent texel rows are gathered per sample. The table may be the quantised uint8 grid
    (texel = toff + tscale·q): interpolating q and decoding afterwards is exact, and a 4x smaller
    table stays in cache.
    """
    rx, ry, rz = np.float32(res[0]), np.float32(res[1]), np.float32(res[2])
    irx, iry, irz = res[0], res[1], res[2]
    nfeat = tab.shape[1]
    base = 4 + 2 * m
    for ax in range(3):
        row = h[ax]
        for s in range(nb):
            row[s] = u[s0 + s, ax]
    for s in range(nb):
        h[3, s] = tn
    sn = cf[0]  # scratch rows reused below for the latent fractions
    cs = cf[1]
    for ax in range(3):
        p = h[ax]
        for s in range(nb):
            a = np.float32(TWO_PI) * p[s]
            sn[s] = _sin(a)
            cs[s] = _sin(a + np.float32(np.pi / 2))
        for j in range(octaves):
            k = 3 * j + ax
            if k < m:
                hs, hc = h[4 + k], h[4 + m + k]
                for s in range(nb):
                    hs[s] = sn[s]
                    hc[s] = cs[s]
            for s in range(nb):
                a_, b_ = sn[s], cs[s]
                sn[s] = np.float32(2.0) * a_ * b_
                cs[s] = np.float32(1.0) - np.float32(2.0) * a_ * a_
    if nfeat == 0:
        return
    # corner indices and weights, vectorised over samples
    fx_, fy_, fz_ = cf[0], cf[1], cf[2]
    b0 = cidx[0]
    for s in range(nb):
        gx = min(max(h[0, s] * rx - np.float32(0.5), np.float32(0.0)), rx - np.float32(1.0))
        gy = min(max(h[1, s] * ry - np.float32(0.5), np.float32(0.0)), ry - np.float32(1.0))
        gz = min(max(h[2, s] * rz - np.float32(0.5), np.float32(0.0)), rz - np.float32(1.0))
        ix = min(np.int64(gx), irx - 2)
        iy = min(np.int64(gy), iry - 2)
        iz = min(np.int64(gz), irz - 2)
        fx_[s], fy_[s], fz_[s] = gx - ix, gy - iy, gz - iz
        b0[s] = (iz * iry + iy) * irx + ix
    for k in range(7, -1, -1):  # corner 0 last: it overwrites b0 in place
        dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
        off = dz * iry * irx + dy * irx + dx
        ck, wk = cidx[k], cw[k]
        for s in range(nb):
            ck[s] = b0[s] + off
            wx = fx_[s] if dx else np.float32(1.0) - fx_[s]
            wy = fy_[s] if dy else np.float32(1.0) - fy_[s]
            wz = fz_[s] if dz else np.float32(1.0) - fz_[s]
            wk[s] = wx * wy * wz
    for s in range(nb):
        zs = z[s]
        zs[:] = 0.0
        for k in range(8):
            w = cw[k, s]
            row = tab[cidx[k, s]]
            for f in range(nfeat):
                zs[f] += w * row[f]
    for f in range(nfeat):
        hr = h[base + f]
        sc, of = tscale[f], toff[f]
        for s in range(nb):
            hr[s] = of + sc * z[s, f]


@njit(inline="always", fastmath=True)
def _layer(w, b, h, g):
    """g[:o] = w @ h[:i] + b for one block: a register-blocked BLAS sgemm, since a plain loop
    is bound by load/store traffic on the accumulators."""
    o_n, i_n = w.shape
    out = g[:o_n]
    np.dot(w, h[:i_n], out)
    for o in range(o_n):
        grow = out[o]
        bias = b[o]
        for s in range(grow.shape[0]):
            grow[s] += bias


@njit(inline="always", fastmath=True)
def _act_row(a, x, y):
    for s in range(x.shape[0]):
        y[s] = _act(a, x[s])


@njit(parallel=True, fastmath=True, cache=True)
def forward(u, tn, m, octaves, res, tab, tscale, toff, flat_w, flat_b, w_off, b_off, shapes, act):
    """Unclamped network output for u (N, 3) float32."""
    n = u.shape[0]
    nfeat = tab.shape[1]
    nl = shapes.shape[0]
    width = max(shapes[0, 1], shapes[0, 0])
    out = np.empty(n, dtype=np.float32)
    nblocks = (n + BLOCK - 1) // BLOCK
    for bi in prange(nblocks):
        s0 = bi * BLOCK
        nb = min(BLOCK, n - s0)
        h = np.empty((width, BLOCK), dtype=np.float32)
        g = np.empty((width, BLOCK), dtype=np.float32)
        cidx = np.empty((8, BLOCK), dtype=np.int64)
        cw = np.empty((8, BLOCK), dtype=np.float32)
        cf = np.empty((3, BLOCK), dtype=np.float32)
        z = np.empty((BLOCK, max(nfeat, 1)), dtype=np.float32)
        _encode_block(u, s0, nb, tn, m, octaves, res, tab, tscale, toff, h, z, cidx, cw, cf)
        for li in range(nl):
            o_n, i_n = shapes[li, 0], shapes[li, 1]
            _layer(flat_w[w_off[li]:w_off[li] + o_n * i_n].reshape(o_n, i_n),
                   flat_b[b_off[li]:b_off[li] + o_n], h, g)
            if li < nl - 1:
                for o in range(o_n):
                    _act_row(act, g[o], h[o])
        for s in range(nb):
            out[s0 + s] = g[0, s]
    return out


@njit(parallel=True, fastmath=True, cache=True)
def adjoint(u, tn, m, octaves, res, tab, tscale, toff, flat_w, flat_b, w_off, b_off, shapes, act):
    """Unclamped output (N,) and d output / d u (N, 3): forward keeping pre-activations, then one
    backward pass through the layers, the Fourier features and the latent interpolation."""
    n = u.shape[0]
    nfeat = tab.shape[1]
    nl = shapes.shape[0]
    width = max(shapes[0, 1], shapes[0, 0])
    c = shapes[0, 0]
    out = np.empty(n, dtype=np.float32)
    grad = np.zeros((n, 3), dtype=np.float32)
    nblocks = (n + BLOCK - 1) // BLOCK
    rx, ry, rz = res[0], res[1], res[2]
    for bi in prange(nblocks):
        s0 = bi * BLOCK
        nb = min(BLOCK, n - s0)
        h = np.empty((width, BLOCK), dtype=np.float32)
        h0 = np.empty((width, BLOCK), dtype=np.float32)
        pre = np.empty((nl, width, BLOCK), dtype=np.float32)
        gbuf = np.empty((width, BLOCK), dtype=np.float32)
        cidx = np.empty((8, BLOCK), dtype=np.int64)
        cw = np.empty((8, BLOCK), dtype=np.float32)
        cf = np.empty((3, BLOCK), dtype=np.float32)
        z = np.empty((BLOCK, max(nfeat, 1)), dtype=np.float32)
        _encode_block(u, s0, nb, tn, m, octaves, res, tab, tscale, toff, h, z, cidx, cw, cf)
        h0[:, :] = h
        for li in range(nl):
            o_n, i_n = shapes[li, 0], shapes[li, 1]
            wo, bo = w_off[li], b_off[li]
            for o in range(o_n):
                for s in range(BLOCK):
                    pre[li, o, s] = flat_b[bo + o]
                for i in range(i_n):
                    wv = flat_w[wo + o * i_n + i]
                    for s in range(BLOCK):
                        pre[li, o, s] += wv * h[i, s]
            if li < nl - 1:
                for o in range(o_n):
                    for s in range(BLOCK):
                        h[o, s] = _act(act, pre[li, o, s])
        for s in range(nb):
            out[s0 + s] = pre[nl - 1, 0, s]
        # backward: g = dout/dh_{l}, starting from the output layer's weights
        wo = w_off[nl - 1]
        for i in range(c):
            for s in range(BLOCK):
                h[i, s] = flat_w[wo + i]
        for li in range(nl - 2, -1, -1):
            o_n, i_n = shapes[li, 0], shapes[li, 1]
            wo = w_off[li]
            for o in range(o_n):
                for s in range(BLOCK):
                    h[o, s] *= _act_grad(act, pre[li, o, s])
            for i in range(i_n):
                for s in range(BLOCK):
                    gbuf[i, s] = 0.0
            for o in range(o_n):
                for i in range(i_n):
                    wv = flat_w[wo + o * i_n + i]
                    for s in range(BLOCK):
                        gbuf[i, s] += wv * h[o, s]
            for i in range(i_n):
                for s in range(BLOCK):
                    h[i, s] = gbuf[i, s]
        # h now holds d out / d input vector
        for s in range(nb):
            gx, gy, gz = h[0, s], h[1, s], h[2, s]
            for k in range(m):
                ax = k % 3
                freq = np.float32(TWO_PI) * np.float32(2.0 ** (k // 3))
                sv, cv = h0[4 + k, s], h0[4 + m + k, s]
                d = freq * (h[4 + k, s] * cv - h[4 + m + k, s] * sv)
                if ax == 0:
                    gx += d
                elif ax == 1:
                    gy += d
                else:
                    gz += d
            if nfeat > 0:
                base = 4 + 2 * m
                px, py, pz = u[s0 + s, 0] * rx - 0.5, u[s0 + s, 1] * ry - 0.5, u[s0 + s, 2] * rz - 0.5
                inx = np.float32(rx) if (px > 0 and px < rx - 1) else np.float32(0.0)
                iny = np.float32(ry) if (py > 0 and py < ry - 1) else np.float32(0.0)
                inz = np.float32(rz) if (pz > 0 and pz < rz - 1) else np.float32(0.0)
                fx, fy, fz = cf[0, s], cf[1, s], cf[2, s]
                for k in range(8):
                    dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
                    t = cidx[k, s]
                    val = np.float32(0.0)
                    for f in range(nfeat):  # the offset drops out: corner weights sum to 1
                        val += h[base + f, s] * tscale[f] * tab[t, f]
                    ax_ = fx if dx else 1 - fx
                    ay_ = fy if dy else 1 - fy
                    az_ = fz if dz else 1 - fz
                    gx += val * (1.0 if dx else -1.0) * ay_ * az_ * inx
                    gy += val * (1.0 if dy else -1.0) * ax_ * az_ * iny
                    gz += val * (1.0 if dz else -1.0) * ax_ * ay_ * inz
            grad[s0 + s, 0] = gx
            grad[s0 + s, 1] = gy
            grad[s0 + s, 2] = gz
    return out, grad
