"""The latent grid's quantisation noise and rate gradient on the CPU, one pass over the table
(core/train/latent_rate.py describes the method; its torch twin runs on a GPU).

A pass over the whole table runs every training step, so it must cost about what Adam's pass
costs: no transcendental functions (the rate model's gradient is a per-channel constant times a
sign) and a counter-based random generator (splitmix64 of the value's index), which LLVM
vectorises and which gives the same noise on any number of threads.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S40 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(40)


@njit(inline="always")
def uniform(seed, i):
    """A uniform float32 in [−0.5, 0.5) for value i of draw `seed` (splitmix64)."""
    z = seed + np.uint64(i) * _GOLDEN
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    z = z ^ (z >> _S31)
    return np.float32(z >> _S40) * np.float32(1.0 / (1 << 24)) - np.float32(0.5)


@njit(fastmath=True, cache=True, nogil=True)
def forward_table(tab, fwd, step, seed, hard, first, last):
    """Rows first..last−1 of the (R, F) latent table as the forward pass sees them: each value
    plus uniform noise of one step (draw `seed`), or with `hard` rounded to its step."""
    nf = tab.shape[1]
    inv = np.float32(1.0) / step
    for r in range(first, last):
        row, frow = tab[r], fwd[r]
        base = np.uint64(r * nf)
        if hard:
            for f in range(nf):
                frow[f] = np.float32(np.rint(row[f] * inv)) * step
        else:
            for f in range(nf):
                frow[f] = row[f] + uniform(seed, base + np.uint64(f)) * step


@njit(fastmath=True, cache=True, nogil=True)
def add_rate_gradient(tab, grad, weight, step, seed, first, last):
    """grad += d(rate)/d(value) = weight[f]·sign(value + its noise of draw `seed`), the Laplace
    code length's slope at the noisy value (the same noise forward_table added)."""
    nf = tab.shape[1]
    for r in range(first, last):
        row, grow = tab[r], grad[r]
        base = np.uint64(r * nf)
        for f in range(nf):
            yn = row[f] + uniform(seed, base + np.uint64(f)) * step
            w = weight[f]
            grow[f] += w if yn > 0 else (-w if yn < 0 else np.float32(0.0))


@njit(fastmath=True, cache=True, nogil=True)
def level_counts(tab, rows_per_key, step, counts):
    """counts[k, f, j] = how many values of channel f in keyframe k round to level j − W/2 (W =
    counts.shape[2]; levels beyond the window count at its edges)."""
    nf = tab.shape[1]
    width = counts.shape[2]
    half = width // 2
    inv = np.float32(1.0) / step
    for r in range(tab.shape[0]):
        k = r // rows_per_key
        row = tab[r]
        for f in range(nf):
            j = np.int64(np.rint(row[f] * inv)) + half
            counts[k, f, min(max(j, 0), width - 1)] += 1
