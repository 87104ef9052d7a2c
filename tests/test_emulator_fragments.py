"""The emulated device's warp collectives and textures, bit-exact against numpy: mma.sync
m16n8k16 (f32 and f16 accumulation) on inputs whose products and sums are exactly
representable, __shfl_sync and __any_sync, and tex3D's linear filtering with 8-bit weights at
texel centres, half-way points, and clamped borders. The test kernel (tests/emulator/fragments.cu)
goes through the kernels' own helpers in cuda/fvsrn.cuh."""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.backends import cuda_emulator
from neuvol.core.paths import CUDA_DIR
from support.requirements import require

HERE = Path(__file__).resolve().parent / "emulator"
_P = ctypes.c_uint64


class FragParams(ctypes.Structure):
    _fields_ = [("a", _P), ("b", _P), ("c", _P), ("d", _P), ("v", _P), ("src", _P), ("shfl", _P), ("any", _P),
                ("tex", _P), ("uvw", _P), ("texout", _P), ("n", ctypes.c_int), ("f16acc", ctypes.c_int),
                ("pred_lane", ctypes.c_int), ("pad", ctypes.c_int)]


@pytest.fixture(scope="module")
def fragments():
    ok, why = cuda_emulator.emulator_status()
    require(ok, why)
    defines = {"NV_CHANNELS": 16, "NV_HIDDEN": 1, "NV_LATENT": 16, "NV_ACT": 0, "NV_GRAD": 0, "NV_FP32ACC": 1,
               "NV_WARPS": 1}
    path = cuda_emulator.build(cuda_emulator.launcher("fragments", "FragParams", "fragments.cu"), [HERE, CUDA_DIR],
                          defines, "fragments")
    lib = cuda_emulator.Library(path)
    assert ctypes.c_uint64.in_dll(lib.dll, "nv_params_size").value == ctypes.sizeof(FragParams)
    return lib


def run(lib, a, b, c, f16acc=False, v=None, src=None, pred_lane=-1, texture=None, uvw=None, seed=0):
    keep = []

    def buf(arr, dtype):
        arr = np.ascontiguousarray(arr, dtype=dtype)
        keep.append(arr)
        return arr

    d = buf(np.zeros((16, 8)), np.float32)
    v = buf(np.arange(32) if v is None else v, np.float32)
    src = buf(np.arange(32) if src is None else src, np.int32)
    shfl, anyr = buf(np.zeros(32), np.float32), buf(np.zeros(32), np.int32)
    uvw = buf(np.zeros((0, 3)) if uvw is None else uvw, np.float32)
    texout = buf(np.zeros((len(uvw), 4)), np.float32)
    tex = cuda_emulator.HostTexture(np.zeros((1, 1, 1, 4), np.uint8) if texture is None else texture)
    handles = buf([tex.handle], np.uint64)
    ptr = lambda x: x.ctypes.data  # noqa: E731
    p = FragParams(ptr(buf(a, np.float32)), ptr(buf(b, np.float32)), ptr(buf(c, np.float32)), ptr(d), ptr(v),
                   ptr(src), ptr(shfl), ptr(anyr), ptr(handles), ptr(uvw), ptr(texout), len(uvw), int(f16acc),
                   pred_lane, 0)
    lib.launch(p, (1,), 32, 64, seed)
    return d, shfl, anyr, texout


def exact_inputs(rng):
    """Small integers times powers of two: every product and partial sum is exact in fp16 and fp32."""
    a = rng.integers(-8, 9, (16, 16)) * 2.0 ** rng.integers(-3, 1, (16, 16))
    b = rng.integers(-8, 9, (16, 8)) * 2.0 ** rng.integers(-3, 1, (16, 8))
    c = rng.integers(-64, 65, (16, 8)) / 8.0
    return a, b, c


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mma_f32_is_exact_and_follows_the_fragment_layout(fragments, seed):
    a, b, c = exact_inputs(np.random.default_rng(seed))
    d, *_ = run(fragments, a, b, c, seed=seed)
    assert np.array_equal(d, (a @ b + c).astype(np.float32))


def test_mma_f16_accumulates_in_halves(fragments):
    a, b, c = exact_inputs(np.random.default_rng(7))
    want = a @ b + c
    assert np.abs(want).max() < 2048  # integers and 1/8 steps up to here are exact halves
    d, *_ = run(fragments, a, b, c, f16acc=True)
    assert np.array_equal(d, want.astype(np.float16).astype(np.float32))


def test_shuffle_and_any(fragments):
    a, b, c = exact_inputs(np.random.default_rng(3))
    v = np.random.default_rng(4).standard_normal(32).astype(np.float32)
    src = (np.arange(32) * 7 + 3) % 32
    _, shfl, anyr, _ = run(fragments, a, b, c, v=v, src=src, pred_lane=13)
    assert np.array_equal(shfl, v[src]) and anyr.tolist() == [1] * 32
    _, _, none, _ = run(fragments, a, b, c, pred_lane=-1)
    assert none.tolist() == [0] * 32


def texture_model(q: np.ndarray, uvw: np.ndarray) -> np.ndarray:
    """CUDA Programming Guide, linear filtering with normalised coordinates and clamp addressing:
    x_B = x N - 0.5, alpha = frac(x_B) in 9-bit fixed point (8 fractional bits), indices clamped."""
    dz, dy, dx, _ = q.shape
    out = np.zeros((len(uvw), 4))
    for n, (x, y, z) in enumerate(uvw.astype(np.float32)):
        idx, w = [], []
        for coord, size in ((x, dx), (y, dy), (z, dz)):
            xb = np.float32(coord) * np.float32(size) - np.float32(0.5)
            i = int(np.floor(xb))
            alpha = np.round((xb - np.floor(xb)) * 256) / 256
            idx.append((min(max(i, 0), size - 1), min(max(i + 1, 0), size - 1)))
            w.append((1 - alpha, alpha))
        for cz in range(2):
            for cy in range(2):
                for cx in range(2):
                    out[n] += (w[0][cx] * w[1][cy] * w[2][cz]) * q[idx[2][cz], idx[1][cy], idx[0][cx]] / 255.0
    return out


def test_texture_filtering_with_8_bit_weights(fragments):
    rng = np.random.default_rng(5)
    q = rng.integers(0, 256, (3, 4, 5, 4), dtype=np.uint8)
    centres = np.array([[(i + 0.5) / 5, (j + 0.5) / 4, (k + 0.5) / 3] for i in range(5) for j in range(4)
                        for k in range(3)])
    halfway = np.array([[1.0 / 5, 1.0 / 4, 1.0 / 3], [0.4, 0.5, 2.0 / 3]])
    borders = np.array([[-0.3, 0.5, 0.5], [1.7, 0.1, 0.9], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.05, 0.95, -5.0]])
    inside = rng.random((40, 3))
    a, b, c = exact_inputs(rng)
    for uvw in (centres, halfway, borders, inside):
        *_, got = run(fragments, a, b, c, texture=q, uvw=uvw)
        np.testing.assert_allclose(got, texture_model(q, uvw), rtol=0, atol=2e-6)
    *_, at_centres = run(fragments, a, b, c, texture=q, uvw=centres)
    assert np.array_equal(at_centres * 255, np.round(at_centres * 255))  # a texel centre is that texel
    # The 8-bit weights are what separates the GPU from an exact trilinear interpolation: at most
    # half a weight step (1/512) per axis of the texel range.
    *_, near = run(fragments, a, b, c, texture=q, uvw=inside)
    exact = texture_model_exact(q, inside)
    assert np.abs(near - exact).max() <= 3 / 512 + 1e-6 and np.abs(near - exact).max() > 0


def texture_model_exact(q, uvw):
    dz, dy, dx, _ = q.shape
    out = np.zeros((len(uvw), 4))
    for n, (x, y, z) in enumerate(uvw):
        c = [float(x) * dx - 0.5, float(y) * dy - 0.5, float(z) * dz - 0.5]
        i = [int(np.floor(v)) for v in c]
        f = [v - np.floor(v) for v in c]
        for cz in range(2):
            for cy in range(2):
                for cx in range(2):
                    w = (f[0] if cx else 1 - f[0]) * (f[1] if cy else 1 - f[1]) * (f[2] if cz else 1 - f[2])
                    ix, iy, iz = (min(max(i[0] + cx, 0), dx - 1), min(max(i[1] + cy, 0), dy - 1),
                                  min(max(i[2] + cz, 0), dz - 1))
                    out[n] += w * q[iz, iy, ix] / 255.0
    return out
