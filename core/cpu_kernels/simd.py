"""One SIMD micro-kernel for numba, written in LLVM IR: four rows of a layer product over a tile.

Why not a plain loop: numba hands LLVM the accumulators as arrays in memory, and LLVM cannot
prove they do not alias the input rows, so every multiply-add of the obvious loop loads and
stores its accumulator (measured: 45 GFLOP/s on one core of the AVX-512 CI machine, against 82
for this kernel, whose accumulators are SSA vectors that live in registers for the whole
reduction). LLVM still picks the instructions (AVX-512, AVX2, NEON), so this is as portable as
any numba code; numba's own `np.dot` would need SciPy, which Blender's Python lacks.
numba's on-disk cache of `forward.forward` keys on forward.py (and train_step.py) alone: after
editing this file, touch those (or clear core/cpu_kernels/__pycache__/) so the kernels compile again.
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

T = 64          # samples per tile: the lane dimension of every row
LANES = 16      # floats per LLVM vector (one AVX-512 register, two AVX2 / four NEON ones)
BLOCK = 4       # output rows per call: 4 x T / LANES = 16 vector accumulators


def _dense(block: int):
    """The intrinsic for `block` output rows (see dense4)."""

    @intrinsic
    def dense(typingctx, x, w, woff, nin, y, o):
        sig = types.void(x, w, woff, nin, y, o)

        def codegen(context, builder, signature, args):
            x_v, w_v, woff_v, nin_v, y_v, o_v = args
            f32, i64, i32 = ir.FloatType(), ir.IntType(64), ir.IntType(32)
            vec = ir.VectorType(f32, LANES)
            fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec, vec, vec]),
                                                 f"llvm.fma.v{LANES}f32")
            data = [builder.bitcast(context.make_array(signature.args[k])(context, builder, v).data, f32.as_pointer())
                    for k, v in ((0, x_v), (1, w_v), (4, y_v))]
            xdata, wdata, ydata = data
            per_row = T // LANES
            zero = ir.Constant(vec, [0.0] * LANES)
            row_len = ir.Constant(i64, T)

            def vector_at(base, offset):
                return builder.bitcast(builder.gep(base, [ir.Constant(i64, offset)]), vec.as_pointer())

            entry = builder.block
            loop = builder.append_basic_block("dense.loop")
            done = builder.append_basic_block("dense.done")
            builder.cbranch(builder.icmp_signed(">", nin_v, ir.Constant(i64, 0)), loop, done)

            builder.position_at_end(loop)
            i = builder.phi(i64)
            i.add_incoming(ir.Constant(i64, 0), entry)
            acc = []
            for _ in range(block * per_row):
                phi = builder.phi(vec)
                phi.add_incoming(zero, entry)
                acc.append(phi)
            x_row = builder.gep(xdata, [builder.mul(i, row_len)])
            xs = [builder.load(vector_at(x_row, v * LANES), align=4) for v in range(per_row)]
            nxt = []
            splat = ir.Constant(ir.VectorType(i32, LANES), [0] * LANES)
            for k in range(block):
                row = builder.add(o_v, ir.Constant(i64, k))
                wk = builder.load(builder.gep(wdata, [builder.add(woff_v, builder.add(builder.mul(row, nin_v), i))]))
                wb = builder.insert_element(ir.Constant(vec, ir.Undefined), wk, ir.Constant(i32, 0))
                wb = builder.shuffle_vector(wb, ir.Constant(vec, ir.Undefined), splat)
                nxt.extend(builder.call(fma, [xs[v], wb, acc[k * per_row + v]]) for v in range(per_row))
            i_next = builder.add(i, ir.Constant(i64, 1))
            i.add_incoming(i_next, loop)
            for phi, value in zip(acc, nxt):
                phi.add_incoming(value, loop)
            builder.cbranch(builder.icmp_signed("<", i_next, nin_v), loop, done)

            builder.position_at_end(done)
            results = []
            for value in nxt:  # phis first: LLVM wants them at the top of the block
                out = builder.phi(vec)
                out.add_incoming(zero, entry)
                out.add_incoming(value, loop)
                results.append(out)
            for k in range(block):
                y_row = builder.gep(ydata, [builder.mul(builder.add(o_v, ir.Constant(i64, k)), row_len)])
                for v in range(per_row):
                    builder.store(results[k * per_row + v], vector_at(y_row, v * LANES), align=4)
            return context.get_dummy_value()

        return sig, codegen

    return dense


dense4 = _dense(BLOCK)
dense4.__doc__ = """y[o + k, :T] = sum_i w[woff + (o + k) * nin + i] * x[i, :T] for k < 4.

x, y: float32 (rows, T) C-contiguous; w: float32 1-D. No bounds checks: the caller's layout
guarantees o + 4 <= rows of y, nin <= rows of x and the weights' extent."""
dense1 = _dense(1)  # one row: the output layer, and what is left of a layer after blocks of 4


def _corner_features(builder, tdata, rdata, k: int, nfeat, f0, quantised: bool):
    """Features f0 .. f0 + 16 of corner k's texel (rows[k]) as a float vector: uint8 widened, or
    float32 loaded as it is."""
    f32, i64, i8 = ir.FloatType(), ir.IntType(64), ir.IntType(8)
    vec = ir.VectorType(f32, 16)
    row = builder.load(builder.gep(rdata, [ir.Constant(i64, k)]))
    ptr = builder.gep(tdata, [builder.add(builder.mul(row, nfeat), f0)])
    if quantised:
        return builder.uitofp(builder.load(builder.bitcast(ptr, ir.VectorType(i8, 16).as_pointer()), align=1), vec)
    return builder.load(builder.bitcast(ptr, vec.as_pointer()), align=4)


@intrinsic
def corners16(typingctx, tab, rows, weights, f0, z):
    """z[f0:f0 + 16] = sum_k weights[k] * tab[rows[k], f0:f0 + 16] over the 8 corners of a cell:
    a trilinear interpolation of 16 latent features, one vector each way.

    tab: uint8 (the quantised grid) or float32 (texels, F) C-contiguous; rows: int64 (8,);
    weights: float32 (8,); z: float32 (F,).
    No bounds checks: the caller keeps f0 + 16 <= F and the rows inside the table.
    """
    if not (isinstance(tab, types.Array) and tab.dtype in (types.uint8, types.float32)):
        return None
    sig = types.void(tab, rows, weights, f0, z)

    def codegen(context, builder, signature, args):
        tab_v, rows_v, weights_v, f0_v, z_v = args
        f32, i64, i32, i8 = ir.FloatType(), ir.IntType(64), ir.IntType(32), ir.IntType(8)
        vec = ir.VectorType(f32, 16)
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec, vec, vec]), "llvm.fma.v16f32")
        tab_a = context.make_array(signature.args[0])(context, builder, tab_v)
        nfeat = builder.extract_value(tab_a.shape, 1)
        quantised = signature.args[0].dtype == types.uint8
        tdata = builder.bitcast(tab_a.data, (i8 if quantised else f32).as_pointer())
        rdata = builder.bitcast(context.make_array(signature.args[1])(context, builder, rows_v).data, i64.as_pointer())
        wdata = builder.bitcast(context.make_array(signature.args[2])(context, builder, weights_v).data, f32.as_pointer())
        zdata = builder.bitcast(context.make_array(signature.args[4])(context, builder, z_v).data, f32.as_pointer())
        splat = ir.Constant(ir.VectorType(i32, 16), [0] * 16)
        acc = ir.Constant(vec, [0.0] * 16)
        for k in range(8):
            qf = _corner_features(builder, tdata, rdata, k, nfeat, f0_v, quantised)
            wk = builder.load(builder.gep(wdata, [ir.Constant(i64, k)]))
            wb = builder.insert_element(ir.Constant(vec, ir.Undefined), wk, ir.Constant(i32, 0))
            wb = builder.shuffle_vector(wb, ir.Constant(vec, ir.Undefined), splat)
            acc = builder.call(fma, [qf, wb, acc])
        builder.store(acc, builder.bitcast(builder.gep(zdata, [f0_v]), vec.as_pointer()), align=4)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def corner_dots16(typingctx, tab, rows, g, f0, dots):
    """dots[k] += sum_f g[f0 + f] * tab[rows[k], f0 + f] for the 8 corners and 16 features: the
    latent interpolation's part of the input gradient, one vector product and sum per corner.

    Types as for `corners16`; g: float32 (F,) (the gradient at the features, scaled); dots:
    float32 (8,).
    """
    if not (isinstance(tab, types.Array) and tab.dtype in (types.uint8, types.float32)):
        return None
    sig = types.void(tab, rows, g, f0, dots)

    def codegen(context, builder, signature, args):
        tab_v, rows_v, g_v, f0_v, dots_v = args
        f32, i64, i8 = ir.FloatType(), ir.IntType(64), ir.IntType(8)
        vec = ir.VectorType(f32, 16)
        reduce = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f32, [f32, vec]),
                                                "llvm.vector.reduce.fadd.v16f32")
        tab_a = context.make_array(signature.args[0])(context, builder, tab_v)
        nfeat = builder.extract_value(tab_a.shape, 1)
        quantised = signature.args[0].dtype == types.uint8
        tdata = builder.bitcast(tab_a.data, (i8 if quantised else f32).as_pointer())
        rdata = builder.bitcast(context.make_array(signature.args[1])(context, builder, rows_v).data, i64.as_pointer())
        gdata = builder.bitcast(context.make_array(signature.args[2])(context, builder, g_v).data, f32.as_pointer())
        ddata = builder.bitcast(context.make_array(signature.args[4])(context, builder, dots_v).data, f32.as_pointer())
        gv = builder.load(builder.bitcast(builder.gep(gdata, [f0_v]), vec.as_pointer()), align=4)
        for k in range(8):
            qf = _corner_features(builder, tdata, rdata, k, nfeat, f0_v, quantised)
            prod = builder.fmul(gv, qf, flags=("fast",))
            slot = builder.gep(ddata, [ir.Constant(i64, k)])
            total = builder.call(reduce, [builder.load(slot), prod], fastmath=("fast",))
            builder.store(total, slot)
        return context.get_dummy_value()

    return sig, codegen


def _gemm(rows: int, vectors: int):
    """The intrinsic for a block of `rows` x `vectors` * LANES outputs (see gemm8x2)."""

    @intrinsic
    def gemm(typingctx, a, aoff, ars, aks, b, boff, bks, c, coff, crs, nk, accumulate):
        sig = types.void(a, aoff, ars, aks, b, boff, bks, c, coff, crs, nk, accumulate)

        def codegen(context, builder, signature, args):
            a_v, aoff_v, ars_v, aks_v, b_v, boff_v, bks_v, c_v, coff_v, crs_v, nk_v, acc_v = args
            f32, i64, i32 = ir.FloatType(), ir.IntType(64), ir.IntType(32)
            vec = ir.VectorType(f32, LANES)
            fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec, vec, vec]),
                                                 f"llvm.fma.v{LANES}f32")
            adata, bdata, cdata = [
                builder.bitcast(context.make_array(signature.args[k])(context, builder, v).data, f32.as_pointer())
                for k, v in ((0, a_v), (4, b_v), (7, c_v))]
            zero = ir.Constant(vec, [0.0] * LANES)
            splat = ir.Constant(ir.VectorType(i32, LANES), [0] * LANES)

            def c_ptr(r, v):
                at = builder.add(coff_v, builder.add(builder.mul(ir.Constant(i64, r), crs_v), ir.Constant(i64, v * LANES)))
                return builder.bitcast(builder.gep(cdata, [at]), vec.as_pointer())

            keep = builder.icmp_signed("!=", acc_v, ir.Constant(i64, 0))
            start = [builder.select(keep, builder.load(c_ptr(r, v), align=4), zero)
                     for r in range(rows) for v in range(vectors)]
            entry = builder.block
            loop = builder.append_basic_block("gemm.loop")
            done = builder.append_basic_block("gemm.done")
            builder.cbranch(builder.icmp_signed(">", nk_v, ir.Constant(i64, 0)), loop, done)

            builder.position_at_end(loop)
            k = builder.phi(i64)
            k.add_incoming(ir.Constant(i64, 0), entry)
            acc = []
            for value in start:
                phi = builder.phi(vec)
                phi.add_incoming(value, entry)
                acc.append(phi)
            b_row = builder.add(boff_v, builder.mul(k, bks_v))
            bs = [builder.load(builder.bitcast(builder.gep(bdata, [builder.add(b_row, ir.Constant(i64, v * LANES))]),
                                               vec.as_pointer()), align=4) for v in range(vectors)]
            a_col = builder.add(aoff_v, builder.mul(k, aks_v))
            nxt = []
            for r in range(rows):
                ar = builder.load(builder.gep(adata, [builder.add(a_col, builder.mul(ir.Constant(i64, r), ars_v))]))
                ab = builder.insert_element(ir.Constant(vec, ir.Undefined), ar, ir.Constant(i32, 0))
                ab = builder.shuffle_vector(ab, ir.Constant(vec, ir.Undefined), splat)
                nxt.extend(builder.call(fma, [ab, bs[v], acc[r * vectors + v]]) for v in range(vectors))
            k_next = builder.add(k, ir.Constant(i64, 1))
            k.add_incoming(k_next, loop)
            for phi, value in zip(acc, nxt):
                phi.add_incoming(value, loop)
            builder.cbranch(builder.icmp_signed("<", k_next, nk_v), loop, done)

            builder.position_at_end(done)
            results = []
            for first, value in zip(start, nxt):
                out = builder.phi(vec)
                out.add_incoming(first, entry)
                out.add_incoming(value, loop)
                results.append(out)
            for r in range(rows):
                for v in range(vectors):
                    builder.store(results[r * vectors + v], c_ptr(r, v), align=4)
            return context.get_dummy_value()

        return sig, codegen

    return gemm


GEMM_ROWS = 8
gemm8x2 = _gemm(GEMM_ROWS, 2)
gemm8x2.__doc__ = """A register-blocked product for the trainer's sample-major tiles:

    C[r, j] (+)= sum_k A[r, k] B[k, j]   for r < 8, j < 32,

with A[r, k] = a[aoff + r·ars + k·aks] (any strides, so A may be a tile or its transpose),
B[k, j] = b[boff + k·bks + j] (rows contiguous), C[r, j] = c[coff + r·crs + j]; k < nk. With
accumulate != 0 the block adds to C, else it overwrites it. The 16 accumulators stay in registers
for the whole reduction. All float32, no bounds checks."""
gemm8x1 = _gemm(GEMM_ROWS, 1)  # 16 columns: what is left of a row after blocks of 32



def _vector_sincos(builder, v, cos: bool):
    """sin v (and cos v) of a float vector as forward._sin computes sin: one range reduction
    to [-π, π], a fold to [-π/2, π/2], the degree-11 polynomial; on [-π, π], cos v = sin(π/2 - |v|)."""
    vec = v.type

    def splat(c):
        return ir.Constant(vec, [float(np.float32(c))] * vec.count)

    def op(name, a, b):
        return getattr(builder, name)(a, b, flags=("fast",))

    floor = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec]), f"llvm.floor.v{vec.count}f32")
    fabs = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec]), f"llvm.fabs.v{vec.count}f32")
    two_pi = 2.0 * np.pi
    turns = builder.call(floor, [op("fadd", op("fmul", v, splat(1.0 / two_pi)), splat(0.5))])
    r = op("fsub", v, op("fmul", turns, splat(two_pi)))
    hp = splat(np.pi / 2)
    f = builder.select(builder.fcmp_ordered(">", r, hp), op("fsub", splat(np.pi), r), r)
    f = builder.select(builder.fcmp_ordered("<", f, splat(-np.pi / 2)), op("fsub", splat(-np.pi), f), f)

    def folded(x):
        x2 = op("fmul", x, x)
        p = splat(-2.5052108e-08)
        for c in (2.7557319e-06, -1.9841270e-04, 8.3333333e-03, -1.6666667e-01):
            p = op("fadd", op("fmul", p, x2), splat(c))
        return op("fadd", x, op("fmul", op("fmul", x, x2), p))

    s = folded(f)
    return (s, folded(op("fsub", hp, builder.call(fabs, [r])))) if cos else (s, None)


def _sin_activation(snake: bool, slope: bool, bias_per_column: bool):
    """The intrinsic for one sin-based activation over a (rows, cols) float32 tile (see
    snake_rows): LLVM's own vectoriser stays at 8 lanes on CPUs that prefer 256-bit vectors, and
    the activations are a fifth of a forward pass."""

    @intrinsic
    def activation(typingctx, src, dst, bias, boff, rows, cols, a):
        if a != types.float32:
            raise TypeError("the snake slope must be a float32")
        sig = types.void(src, dst, bias, boff, rows, cols, a)

        def codegen(context, builder, signature, args):
            src_v, dst_v, bias_v, boff_v, rows_v, cols_v, a_v = args
            f32, i64, i32 = ir.FloatType(), ir.IntType(64), ir.IntType(32)
            vec = ir.VectorType(f32, LANES)
            sdata, ddata, bdata = [
                builder.bitcast(context.make_array(signature.args[k])(context, builder, v).data, f32.as_pointer())
                for k, v in ((0, src_v), (1, dst_v), (2, bias_v))]
            splat0 = ir.Constant(ir.VectorType(i32, LANES), [0] * LANES)

            def broadcast(x):
                b = builder.insert_element(ir.Constant(vec, ir.Undefined), x, ir.Constant(i32, 0))
                return builder.shuffle_vector(b, ir.Constant(vec, ir.Undefined), splat0)

            def at(base, index):
                return builder.bitcast(builder.gep(base, [index]), vec.as_pointer())

            av = broadcast(a_v)
            with cgutils.for_range(builder, rows_v) as row:
                r = row.index
                row_bias = None if bias_per_column else broadcast(builder.load(builder.gep(bdata, [builder.add(boff_v, r)])))
                chunks = builder.sdiv(cols_v, ir.Constant(i64, LANES))
                with cgutils.for_range(builder, chunks) as chunk:
                    j = builder.mul(chunk.index, ir.Constant(i64, LANES))
                    offset = builder.add(builder.mul(r, cols_v), j)
                    b = builder.load(at(bdata, builder.add(boff_v, j)), align=4) if bias_per_column else row_bias
                    v = builder.fadd(builder.load(at(sdata, offset), align=4), b, flags=("fast",))
                    s, c = _vector_sincos(builder, v, cos=slope)
                    if snake:
                        out = builder.fadd(builder.fmul(av, v, flags=("fast",)), builder.fmul(s, s, flags=("fast",)),
                                           flags=("fast",))
                    else:
                        out = s
                    builder.store(out, at(ddata, offset), align=4)
                    if slope:  # snake: a + sin 2v = a + 2 sin v cos v; sine: cos v
                        d = (builder.fadd(av, builder.fmul(builder.fmul(s, c, flags=("fast",)),
                                                           ir.Constant(vec, [2.0] * LANES), flags=("fast",)),
                                          flags=("fast",)) if snake else c)
                        builder.store(d, at(sdata, offset), align=4)
            return context.get_dummy_value()

        return sig, codegen

    return activation


snake_rows = _sin_activation(snake=True, slope=False, bias_per_column=False)
snake_rows.__doc__ = """dst[r, j] = a·v + sin²v, v = src[r, j] + bias[boff + r], over a C-contiguous
(rows, cols) tile (cols a multiple of 16; src may be dst): the evaluator's feature-major layers.
sine_rows: dst = sin v. The *_slopes variants take the bias per column (bias[boff + j]: the
trainer's sample-major tiles) and also overwrite src with the activation's slope at v
(a + sin 2v, cos v), which the backward pass multiplies by. No bounds checks."""
sine_rows = _sin_activation(snake=False, slope=False, bias_per_column=False)
snake_slopes = _sin_activation(snake=True, slope=True, bias_per_column=True)
sine_slopes = _sin_activation(snake=False, slope=True, bias_per_column=True)
