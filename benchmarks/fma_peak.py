"""The machine's own FMA peak, measured: independent float32 vector multiply-adds with nothing
else in the loop, on every core. The benchmarks report their throughput as a share of it.

    python benchmarks/fma_peak.py
"""
from __future__ import annotations

import time

import numba
import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

CHAINS, LANES = 16, 16  # 16 independent accumulators of 16 floats: enough to hide FMA latency


@intrinsic
def _fma_chains(typingctx, n):
    """Run n iterations of CHAINS independent vector FMAs; returns their sum (so none is dead)."""
    sig = types.float32(n)

    def codegen(context, builder, signature, args):
        f32, i64 = ir.FloatType(), ir.IntType(64)
        vec = ir.VectorType(f32, LANES)
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec, vec, vec]),
                                             f"llvm.fma.v{LANES}f32")
        a = ir.Constant(vec, [0.999] * LANES)
        b = ir.Constant(vec, [1e-3] * LANES)
        entry, loop, done = builder.block, builder.append_basic_block("l"), builder.append_basic_block("d")
        builder.branch(loop)
        builder.position_at_end(loop)
        i = builder.phi(i64)
        i.add_incoming(ir.Constant(i64, 0), entry)
        acc = []
        for c in range(CHAINS):
            p = builder.phi(vec)
            p.add_incoming(ir.Constant(vec, [float(c)] * LANES), entry)
            acc.append(p)
        nxt = [builder.call(fma, [p, a, b]) for p in acc]
        for p, v in zip(acc, nxt):
            p.add_incoming(v, loop)
        i_next = builder.add(i, ir.Constant(i64, 1))
        i.add_incoming(i_next, loop)
        builder.cbranch(builder.icmp_signed("<", i_next, args[0]), loop, done)
        builder.position_at_end(done)
        total = nxt[0]
        for v in nxt[1:]:
            total = builder.fadd(total, v)
        return builder.extract_element(total, ir.Constant(ir.IntType(32), 0))

    return sig, codegen


@njit(parallel=True)
def _run(threads, n):
    out = np.zeros(threads, np.float32)
    for t in prange(threads):
        out[t] = _fma_chains(n)
    return out


def fma_peak_flops(threads: int | None = None, seconds: float = 0.5) -> float:
    """float32 FLOP/s of `threads` cores (default numba's) doing nothing but FMAs."""
    threads = threads or numba.get_num_threads()
    _run(threads, 1000)
    n = 1 << 20
    while True:
        t = time.perf_counter()
        _run(threads, n)
        dt = time.perf_counter() - t
        if dt > seconds:
            return threads * n * CHAINS * LANES * 2 / dt
        n *= 2


if __name__ == "__main__":
    for th in sorted({1, numba.get_num_threads()}):
        print(f"{th} thread(s): {fma_peak_flops(th) / 1e9:.0f} GFLOP/s float32 FMA peak")
