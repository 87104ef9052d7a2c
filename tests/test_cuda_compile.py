"""The CUDA kernels compile with NVRTC (no GPU needed) without spills and with tensor cores,
and the host's mirrors of their shared-memory layout and parameter structs agree with them."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from support.requirements import require_module  # noqa: E402

require_module("cuda.bindings.nvrtc", "NVRTC compiles the CUDA kernels")

from neuvol.core.backends import cuda_abi, cuda_driver, cuda_variants as cb, nvrtc  # noqa: E402
from neuvol.core.cli.cuda import add_commands  # noqa: E402
from neuvol.core.model.config import NetworkConfig  # noqa: E402
from neuvol.core.backends.cuda_check import run_check  # noqa: E402

ARCHS = ["sm_80", "sm_90"]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    # One cache per test session: repeat compilations inside the run are hits, and the user's
    # cache is never touched.
    monkeypatch.setenv("NEUVOL_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "cuda-cache"))


def _representative() -> list[cb.KernelVariant]:
    """Every shape and activation, both gradient methods, both render modes and accumulations,
    with the widest network only in its hardest variants (adjoint, iso and DVR) to keep the run
    short."""
    out = []
    for i, (c, layers) in enumerate(cb.CHECK_SHAPES):
        act = cb.ACTIVATIONS[i % len(cb.ACTIVATIONS)]
        out.append(cb.fitted(cb.KernelVariant("render", c, layers, 16, act, "adjoint", "iso")))
        if c >= 96:  # DVR + adjoint + fp32 accumulation: the widest network's most registers
            out.append(cb.fitted(cb.KernelVariant("render", c, layers, 16, "snakealt", "adjoint", "dvr")))
        else:
            out.append(cb.fitted(cb.KernelVariant("render", c, layers, 16, act, "fd", "dvr", fp32_accum=i % 2 == 0)))
    out.append(cb.fitted(cb.KernelVariant("sample", 32, 3, 16, "snakealt", "adjoint", fp32_accum=False)))
    out.append(cb.fitted(cb.KernelVariant("sample", 48, 6, 16, "snake", "fd")))
    out.append(cb.fitted(cb.KernelVariant("render", 32, 3, 16, "snakealt", "none", "dvr")))
    return out


def _assert_clean(results):
    bad = [(r.variant.name, r.arch, r.problems) for r in results if not r.ok]
    assert not bad, bad
    for r in results:
        assert r.kernel.spill_stores == 0 and r.kernel.spill_loads == 0 and r.kernel.stack_bytes == 0
        assert r.kernel.tensor_cores and "mma.sync.aligned.m16n8k16" in r.kernel.ptx
        assert 0 < r.kernel.registers <= 255


def _quick() -> list[cb.KernelVariant]:
    """The default run's share (the wide networks take minutes): a render variant with adjoint
    gradients and DVR, and a sampling one."""
    return [cb.fitted(cb.KernelVariant("render", 32, 3, 16, "snakealt", "adjoint", "dvr")),
            cb.fitted(cb.KernelVariant("sample", 32, 3, 16, "snakealt", "adjoint"))]


def test_a_render_and_a_sample_variant_compile_clean():
    _assert_clean(run_check(ARCHS, _quick()))


@pytest.mark.slow  # a minute and more on 2 cores
def test_representative_variants_compile_clean_for_sm80_and_sm90():
    _assert_clean(run_check(ARCHS, _representative()))


@pytest.mark.slow
def test_every_product_variant_compiles_clean():
    """For sm_90, the H100-class target; sm_80 compiles the representative set above. Both
    architectures' every variant took 21 of CI's 90 minutes on a loaded 2-core machine;
    `neuvol cuda-check` (both by default) checks them all."""
    _assert_clean(run_check(ARCHS[1:]))


def test_cache_returns_the_same_image(tmp_path, monkeypatch):
    monkeypatch.setenv("NEUVOL_CACHE_DIR", str(tmp_path))
    v = cb.KernelVariant("sample", 32, 3, 16)
    first = nvrtc.compile_variant(v, "sm_90")
    second = nvrtc.compile_variant(v, "sm_90")
    assert not first.cached and second.cached
    assert second.cubin == first.cubin and second.registers == first.registers
    assert nvrtc.compile_variant(v, "sm_80").cubin != first.cubin  # the arch is part of the key


def test_runtime_variant_is_one_of_the_checked_ones():
    cfg = NetworkConfig()  # the default network, 3 x 32, F = 16
    names = {v.name for v in cb.check_variants()}
    for kernel, grad, mode in (("sample", "none", "dvr"), ("render", "fd", "iso"), ("render", "adjoint", "dvr")):
        assert cb.variant_for(cfg, kernel, grad, mode).name in names


def test_weight_blob_layout():
    cfg = NetworkConfig(channels=32, hidden_layers=2, latent_features=16)
    rng = np.random.default_rng(1)
    weights = [rng.standard_normal(s).astype(np.float16) for s in cfg.layer_shapes()]
    biases = [rng.standard_normal(s[0]).astype(np.float16) for s in cfg.layer_shapes()]
    v = cb.variant_for(cfg, "sample")
    blob = cb.pack_blob(weights, biases, v)
    w0 = blob[: 32 * 56 * 2].view(np.float16).reshape(32, 56)
    assert np.array_equal(w0[:, :48], weights[0]) and not w0[:, 48:].any()
    off = 32 * 56 * 2 + 32 * 40 * 2
    wout = blob[off: off + 8 * 40 * 2].view(np.float16).reshape(8, 40)
    assert np.array_equal(wout[0, :32], weights[2][0]) and not wout[1:].any()
    bias = blob[off + 8 * 40 * 2:].view(np.float32)
    assert np.array_equal(bias[:64], np.concatenate(biases[:2]).astype(np.float32))
    assert bias[64] == np.float32(biases[2][0])


def test_params_struct_sizes_match_kernels():
    # compile_variant checks both mirrors against the PTX and raises on a mismatch
    for v in (cb.KernelVariant("sample", 32, 3, 16, gradient="fd"), cb.KernelVariant("render", 48, 6, 32)):
        k = nvrtc.compile_variant(v, "sm_90")
        assert nvrtc._ptx_constant(k.ptx, "nv_params_size")[0] == __import__("ctypes").sizeof(cuda_abi.params_struct(v))


def test_cuda_status_gives_a_one_line_reason():
    ok, reason = cuda_driver.cuda_status()
    assert reason and "\n" not in reason


def test_cli_cuda_check_json(capsys, monkeypatch):
    monkeypatch.setattr(cb, "check_variants", _quick)
    import neuvol.core.backends.cuda_check as cc
    monkeypatch.setattr(cc, "check_variants", _quick)
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["cuda-check", "--arch", "sm_90", "--json"])
    assert args.func(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["failed"] == 0 and doc["variants"] == len(_quick())
    row = doc["results"][0]
    assert {"registers", "dynamic_smem", "spill_stores", "tensor_cores"} <= set(row)
