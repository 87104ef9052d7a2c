"""One fused training step of the fV-SRN network on the CPU: forward, loss and backward of a range
of samples in one numba kernel (`train_step`), with the reference interpolated in the same pass.

The evaluator's kernel (core/cpu_kernels/forward.py) keeps a tile feature-major, (width, T), because it
only ever multiplies by the weights. Training also needs the weight gradient, G·Xᵀ over the
samples, whose reduction runs along the samples: in a feature-major tile that is a horizontal sum
per weight. Sample-major tiles, (T, width), make all three products of a step — X·Wᵀ forward,
G·W backward, Gᵀ·X for the weights — one register-blocked micro-kernel (`simd.gemm8x2`) whose
accumulators stay in registers over the whole reduction, and give every sample its latent
gradient as one contiguous row for the scatter into the grid.

The caller (core/train/cpu_step.py) runs one call per thread on its share of a batch sorted by
latent cell (`sort_keys`), so consecutive samples gather and scatter neighbouring texels and each
share covers one stretch of the latent table: the threads write the shared gradient table each in
rows of its own (`row_span`) and hold no GIL.

Tiles and rows are indexed by loop counters, never by a computed flat index: numba's wrap-around
of negative indices on a computed index keeps LLVM from vectorising a loop (it turned a bias add
into a gather and cost a fifth of the step).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .forward import _sin
from .simd import GEMM_ROWS, LANES, corners16, gemm8x1, gemm8x2, sine_slopes, snake_slopes

TT = 32  # samples per tile: a tile's layer inputs, activation slopes and gradients stay in L1/L2


@njit(inline="always", fastmath=True)
def _product(a, aoff, ars, aks, b, boff, bks, c, coff, crs, nrows, ncols, nk, accumulate):
    """C (+)= A·B for nrows (a multiple of 8) by ncols (a multiple of 16): blocks of 8 x 32, then a
    last strip of 16 columns."""
    for r in range(0, nrows, GEMM_ROWS):
        j = 0
        while j + 2 * LANES <= ncols:
            gemm8x2(a, aoff + r * ars, ars, aks, b, boff + j, bks, c, coff + r * crs + j, crs, nk, accumulate)
            j += 2 * LANES
        if j < ncols:
            gemm8x1(a, aoff + r * ars, ars, aks, b, boff + j, bks, c, coff + r * crs + j, crs, nk, accumulate)


@njit(inline="always", fastmath=True)
def _texel(vol, at, lut):
    """One voxel as float32; a float16 volume arrives as its uint16 bits and decodes by table."""
    return lut[np.int64(vol[at])] if lut.size else np.float32(vol[at])


@njit(inline="always", fastmath=True)
def _cell(p, r):
    """Texture-style sampling along one axis (voxel centres at (i + 0.5) / r, clamped to the outer
    centres, as model.trilinear_corners): the lower texel and the upper one's weight."""
    g = min(max(p * np.float32(r) - np.float32(0.5), np.float32(0.0)), np.float32(r - 1))
    i = max(min(np.int64(g), r - 2), 0)
    return i, g - np.float32(i)


@njit(inline="always", fastmath=True)
def _reference(vol, dims, lut, lo, inv, frame, px, py, pz):
    """The trilinearly interpolated, normalised target of one sample in frame `frame`."""
    rx, ry, rz = dims[0], dims[1], dims[2]
    ix, fx = _cell(px, rx)
    iy, fy = _cell(py, ry)
    iz, fz = _cell(pz, rz)
    base = ((frame * rz + iz) * ry + iy) * rx + ix
    sx, sy, sz = min(1, rx - 1), min(1, ry - 1) * rx, min(1, rz - 1) * rx * ry
    acc = np.float32(0.0)
    for k in range(8):
        dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
        wk = ((fx if dx else np.float32(1.0) - fx) * (fy if dy else np.float32(1.0) - fy)
              * (fz if dz else np.float32(1.0) - fz))
        acc += wk * _texel(vol, base + dx * sx + dy * sy + dz * sz, lut)
    return (acc - lo) * inv


@njit(inline="always", fastmath=True)
def _encode_rows(u, order, s0, n, key, wkey, tn, m, res, tab, keyframes, x, four, rows, cw, z1, z2):
    """The network input of samples order[s0 .. s0 + TT] as rows of x (TT, width): [p, t, sin,
    cos, latent], the latent grid interpolated within the sample's keyframe pair (16 corners) or
    the single grid (8); the corners' texel rows and weights stay in rows / cw for the backward
    pass. Past n the last sample repeats (its gradient is zero)."""
    base = 4 + 2 * m
    nfeat = tab.shape[1]
    for t in range(TT):
        s = order[min(s0 + t, n - 1)]
        x[t, 0], x[t, 1], x[t, 2] = u[s, 0], u[s, 1], u[s, 2]
        x[t, 3] = tn[s] if tn.size else np.float32(0.0)
        for a in range(3):
            four[a, t] = u[s, a]
    for k in range(m):  # feature-major (positions in rows 0-2), so each lane loop vectorises
        ax = k % 3
        octave = np.float32(1 << (k // 3 + 1))
        for t in range(TT):
            r = four[ax, t] * octave
            r = r - np.float32(2.0) * np.floor(r * np.float32(0.5))
            a = np.float32(np.pi) * r
            four[3 + k, t] = _sin(a)
            four[3 + m + k, t] = _sin(a + np.float32(np.pi / 2))
    for t in range(TT):
        row = x[t, 4:]
        for j in range(2 * m):
            row[j] = four[3 + j, t]
    if nfeat == 0:
        return
    rx, ry = res[0], res[1]
    texels = res[0] * res[1] * res[2]
    for t in range(TT):
        s = order[min(s0 + t, n - 1)]
        ix, fx = _cell(u[s, 0], res[0])
        iy, fy = _cell(u[s, 1], res[1])
        iz, fz = _cell(u[s, 2], res[2])
        b0 = (iz * ry + iy) * rx + ix
        if key.size:
            a = key[s]
            second = min(a + 1, keyframes - 1)
            wb = wkey[s]
        else:
            a, second, wb = 0, 0, np.float32(0.0)
        for k in range(8):
            dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
            wk = ((fx if dx else np.float32(1.0) - fx) * (fy if dy else np.float32(1.0) - fy)
                  * (fz if dz else np.float32(1.0) - fz))
            corner = b0 + dz * ry * rx + dy * rx + dx
            rows[t, k], cw[t, k] = a * texels + corner, wk * (np.float32(1.0) - wb)
            rows[t, 8 + k], cw[t, 8 + k] = second * texels + corner, wk * wb
        f = 0
        while f < nfeat:
            corners16(tab, rows[t, :8], cw[t, :8], f, z1)
            if key.size:
                corners16(tab, rows[t, 8:], cw[t, 8:], f, z2)
            f += 16
        row = x[t, base:]
        if key.size:
            for g in range(nfeat):
                row[g] = z1[g] + z2[g]
        else:
            for g in range(nfeat):
                row[g] = z1[g]


@njit(inline="always", fastmath=True)
def _activate(p, x, bias, boff, act):
    """x = act(p + bias), and p = act'(p + bias), the slope the backward pass multiplies by, over
    (TT, nout) tiles, 16 lanes at a time (simd.snake_slopes): snake's sin 2v = 2 sin v cos v and
    sine's cos v come from the same range reduction as sin v, and the backward pass is a product."""
    nout = p.shape[1]
    if act == 0 or act == 1:
        snake_slopes(p, x, bias, boff, TT, nout, np.float32(0.5) if act == 0 else np.float32(1.0))
    elif act == 2:
        sine_slopes(p, x, bias, boff, TT, nout, np.float32(0.0))
    else:
        bl = bias[boff:boff + nout]
        for t in range(TT):
            for o in range(nout):
                v = p[t, o] + bl[o]
                x[t, o] = max(v, np.float32(0.0))
                p[t, o] = np.float32(1.0) if v > 0 else np.float32(0.0)


@njit(fastmath=True, cache=True, nogil=True)
def sort_keys(u, frame, res, keys):
    """A uint16 key per sample whose order walks the latent grid (and the frames) in memory
    order, so a sorted batch gathers and scatters texels and voxels nearly sequentially: the
    sample's frame, then its latent cell, coarsened to 16 bits where there are more."""
    texels = res[0] * res[1] * res[2]
    frames = 1
    for s in range(frame.size):
        frames = max(frames, frame[s] + 1)
    shift = 0
    while (frames * texels - 1) >> shift >= 1 << 16:
        shift += 1
    for s in range(u.shape[0]):
        ix = _cell(u[s, 0], res[0])[0]
        iy = _cell(u[s, 1], res[1])[0]
        iz = _cell(u[s, 2], res[2])[0]
        f = frame[s] if frame.size else 0
        keys[s] = np.uint16((f * texels + (iz * res[1] + iy) * res[0] + ix) >> shift)


@njit(fastmath=True, cache=True, nogil=True)
def row_span(u, order, key, res, keyframes):
    """The first and last latent-table row that the samples u[order] interpolate from."""
    rx, ry = res[0], res[1]
    texels = res[0] * res[1] * res[2]
    first, last = texels * keyframes, -1
    for i in range(order.size):
        s = order[i]
        b0 = (_cell(u[s, 2], res[2])[0] * ry + _cell(u[s, 1], ry)[0]) * rx + _cell(u[s, 0], rx)[0]
        a = key[s] if key.size else 0
        second = min(a + 1, keyframes - 1) if key.size else 0
        first = min(first, a * texels + b0)
        last = max(last, second * texels + b0 + rx * ry + rx + 1)
    return first, last


@njit(fastmath=True, cache=True, nogil=True)
def train_step(u, order, key, wkey, tn, frame, vol, dims, lut, lo, inv, m, res, tab, keyframes, w, wt, b,
               layout, act, l2, inv_n, gw, gb, gtab, own_lo, own_hi, priv, stats):
    """Forward, loss and backward of the samples u[order] (u: (N, 3)) against the volume: their
    gradients into gw / gb, and into rows own_lo .. own_hi of gtab, where rows below own_lo go
    to priv (from row priv_lo = own_lo - len(priv)) instead: threads sharing gtab each own a
    range of it, so none waits for another; sum |d| and sum d² into stats (float64 (2,)).

    order: which samples, in which order (a share of a batch sorted by `sort_keys`).
    key, wkey, tn: per sample keyframe, weight of the next keyframe and time input (empty for a
    single volume / no direct time); frame: per sample frame of vol (empty: frame 0).
    vol: the frames flat (S·Z·Y·X), any integer dtype or float32, dims (X, Y, Z); lut: float32
    values of a uint16-viewed float16 volume (else empty); the target is (value - lo)·inv.
    tab: the latent grids (keyframes·texels, F) float32. w / wt: every layer's (out, in) /
    (in, out) matrix row-major, one after the other; layout (L, 4): out, in, offset into w and wt,
    offset into b. l2: squared error (else absolute); inv_n: 1 / the size of the whole batch
    (all threads' shares): the loss is its mean.
    """
    n = order.size
    gw[:] = 0
    gb[:] = 0
    stats[:] = 0
    gtab[own_lo:own_hi + 1] = 0
    priv[:] = 0
    priv_lo = own_lo - priv.shape[0]
    nl = layout.shape[0]
    last = nl - 1
    nfeat = tab.shape[1]
    base = 4 + 2 * m
    width = 0
    xo = np.zeros(nl + 1, np.int64)  # offsets of each layer's input tile (TT, in)
    po = np.zeros(nl, np.int64)      # and of each hidden layer's activation slope tile (TT, out)
    for li in range(nl):
        width = max(width, layout[li, 0], layout[li, 1])
        xo[li + 1] = xo[li] + TT * layout[li, 1]
        if li < last:
            po[li + 1] = po[li] + TT * layout[li, 0]
    xbuf = np.empty(xo[nl], np.float32)
    pbuf = np.empty(max(po[last], 1), np.float32)
    gbuf = np.empty(TT * width, np.float32)
    g2buf = np.empty(TT * width, np.float32)
    four = np.empty((3 + 2 * m, TT), np.float32)
    rows = np.empty((TT, 16), np.int64)
    cw = np.empty((TT, 16), np.float32)
    z1, z2 = np.empty(max(nfeat, 16), np.float32), np.empty(max(nfeat, 16), np.float32)
    gout = np.empty(TT, np.float32)
    bacc, wacc = np.empty(width, np.float32), np.empty(width, np.float32)
    wl, bl, cl = layout[last, 2], layout[last, 3], layout[last, 1]
    wout = w[wl:wl + cl]
    x0 = xbuf[:xo[1]].reshape(TT, layout[0, 1])
    xl = xbuf[xo[last]:].reshape(TT, cl)
    gl = gbuf[:TT * cl].reshape(TT, cl)
    ref = np.empty(n, np.float32)
    for i in range(n):  # the targets first, in one short loop: many voxel loads in flight at once
        s = order[i]
        ref[i] = _reference(vol, dims, lut, lo, inv, frame[s] if frame.size else 0, u[s, 0], u[s, 1], u[s, 2])
    for s0 in range(0, n, TT):
        valid = min(TT, n - s0)
        _encode_rows(u, order, s0, n, key, wkey, tn, m, res, tab, keyframes, x0, four, rows, cw, z1, z2)
        for li in range(last):
            nout, nin, woff, boff = layout[li, 0], layout[li, 1], layout[li, 2], layout[li, 3]
            _product(xbuf, xo[li], nin, 1, wt, woff, nout, pbuf, po[li], nout, TT, nout, nin, 0)
            _activate(pbuf[po[li]:po[li] + TT * nout].reshape(TT, nout),
                      xbuf[xo[li + 1]:xo[li + 2]].reshape(TT, nout), b, boff, act)
        for t in range(TT):  # the output, the loss and its gradient
            gout[t] = np.float32(0.0)
            if t >= valid:
                continue
            y = b[bl]
            for i in range(cl):
                y += xl[t, i] * wout[i]
            d = y - ref[s0 + t]
            stats[0] += abs(d)
            stats[1] += d * d
            gout[t] = inv_n * (np.float32(2.0) * d if l2 else (np.float32(1.0) if d > 0 else
                                                               np.float32(-1.0) if d < 0 else np.float32(0.0)))
        bacc[0] = np.float32(0.0)
        for i in range(cl):
            wacc[i] = np.float32(0.0)
        for t in range(TT):  # into local sums: accumulating in gw / gb would chain every add
            bacc[0] += gout[t]   # through a store and a load
            for i in range(cl):
                wacc[i] += gout[t] * xl[t, i]
                gl[t, i] = gout[t] * wout[i]
        gb[bl] += bacc[0]
        gwout = gw[wl:wl + cl]
        for i in range(cl):
            gwout[i] += wacc[i]
        g, g2 = gbuf, g2buf  # g: (TT, nout) rows of the layer's output gradient, flat
        for li in range(last - 1, -1, -1):
            nout, nin, woff, boff = layout[li, 0], layout[li, 1], layout[li, 2], layout[li, 3]
            gt = g[:TT * nout].reshape(TT, nout)
            slope = pbuf[po[li]:po[li] + TT * nout].reshape(TT, nout)
            for t in range(TT):
                for o in range(nout):
                    gt[t, o] *= slope[t, o]
            for o in range(nout):
                bacc[o] = np.float32(0.0)
            for t in range(TT):
                for o in range(nout):
                    bacc[o] += gt[t, o]
            gbl = gb[boff:boff + nout]
            for o in range(nout):
                gbl[o] += bacc[o]
            # weights: gW (nout, nin) += Gᵀ (nout, TT) · X (TT, nin)
            _product(g, 0, 1, nout, xbuf, xo[li], nin, gw, woff, nin, nout, nin, TT, 1)
            if li > 0:  # G (TT, nin) = G (TT, nout) · W (nout, nin)
                _product(g, 0, nout, 1, w, woff, nin, g2, 0, nin, TT, nin, nout, 0)
                g, g2 = g2, g
            elif nfeat:  # only the latent columns of the input matter: (TT, F)
                _product(g, 0, nout, 1, w, woff + base, nin, g2, 0, nfeat, TT, nfeat, nout, 0)
        if nfeat == 0:
            continue
        nc = 16 if key.size else 8
        glat = g2[:TT * nfeat].reshape(TT, nfeat)
        for t in range(valid):
            for k in range(nc):
                r, wk = rows[t, k], cw[t, k]
                into = gtab[r] if r >= own_lo else priv[r - priv_lo]  # a row: index it by counters
                for f in range(nfeat):
                    into[f] += wk * glat[t, f]
