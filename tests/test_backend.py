"""Backend choice (core/backend.py) for decode, evaluate and render: the GPU when usable, the CPU
with a one-line reason otherwise, and a fallback with NVRTC's log when a kernel does not compile.
The GPU itself is replaced by stand-ins here: this machine has none (benchmarks/gpu_check.sh
checks the real kernels against the CPU on a GPU)."""
from __future__ import annotations

import threading

import numpy as np
import pytest

import neuvol.core.cuda_backend as cb
from neuvol.core import cli
from neuvol.core.asset import load_asset
from neuvol.core.backend import AssetRenderer, PointSampler
from neuvol.core.camera import Camera
from neuvol.core.errors import NeuvolError
from neuvol.core.evaluator import Evaluator, decode
from neuvol.core.transfer import resolve_tf
from neuvol.core.volume_io import read_volume
from test_render_cli import random_asset


class FakeGpuSampler:
    """Answers 0.25 everywhere, so a result shows which backend produced it."""

    def __init__(self, asset):
        self.asset = asset

    def sample(self, u, time=None):
        return np.full(len(u), 0.25, np.float32)


class BrokenKernel:
    def __init__(self, asset):
        pass

    def sample(self, *_args):
        raise cb.CudaCompileError("NVRTC failed to compile sample-c16x2 for sm_90", "render.cu(1): error: boom")

    render = sample


@pytest.fixture
def gpu_present(monkeypatch):
    monkeypatch.setattr(cb, "cuda_status", lambda: (True, "NVIDIA Fake (sm_90)"))


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(cb, "cuda_status", lambda: (False, "no NVIDIA driver: libcuda.so not found"))


def test_cpu_device_never_asks_for_cuda(tmp_path, monkeypatch):
    monkeypatch.setattr(cb, "cuda_status", lambda: pytest.fail("cuda_status called for --device cpu"))
    s = PointSampler(load_asset(random_asset(tmp_path / "a.nvol")), "cpu")
    assert s.backend == "cpu"


def test_auto_without_gpu_says_why_and_matches_the_evaluator(tmp_path, no_gpu):
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    said = []
    s = PointSampler(asset, "auto", said.append)
    assert s.backend == "cpu" and said == ["evaluating on the CPU (no NVIDIA driver: libcuda.so not found)"]
    u = np.random.default_rng(0).random((100, 3), dtype=np.float32)
    assert np.array_equal(s.sample(u), Evaluator(asset).sample(u))
    with pytest.raises(NeuvolError, match="CUDA device requested but not usable: no NVIDIA driver"):
        PointSampler(asset, "cuda")


def test_gpu_sampler_is_used_when_present(tmp_path, gpu_present, monkeypatch):
    monkeypatch.setattr(cb, "CudaEvaluator", FakeGpuSampler)
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    s = PointSampler(asset, "auto")
    assert s.backend == "cuda"
    lo, hi = asset.value_range
    assert np.allclose(decode(asset, (4, 3, 2), sampler=s), lo + 0.25 * (hi - lo))


def test_compile_error_falls_back_with_the_log_or_fails_for_cuda(tmp_path, gpu_present, monkeypatch):
    monkeypatch.setattr(cb, "CudaEvaluator", BrokenKernel)
    monkeypatch.setattr(cb, "CudaRenderer", BrokenKernel)
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    u = np.random.default_rng(1).random((50, 3), dtype=np.float32)
    said = []
    s = PointSampler(asset, "auto", said.append)
    assert np.array_equal(s.sample(u), Evaluator(asset).sample(u))
    assert s.backend == "cpu" and "error: boom" in said[0] and said[0].startswith("CUDA kernel did not compile")
    with pytest.raises(NeuvolError, match="CUDA kernel did not compile: NVRTC failed"):
        PointSampler(asset, "cuda").sample(u)
    said.clear()
    r = AssetRenderer(asset, "auto", said.append)
    cam = Camera.orbit(30.0, 20.0, 3.0, 40.0, 8, 8, target=(0.5, 0.5, 0.5))
    img = r.render(cam, resolve_tf("grayscale"), None, np.eye(4), None)
    assert img.rgba.shape == (8, 8, 4) and r.backend == "cpu" and "rendering on the CPU" in said[0]


def test_decode_and_evaluate_cli_take_a_device(tmp_path, capsys, no_gpu):
    asset = random_asset(tmp_path / "a.nvol")
    out = tmp_path / "a.npy"
    assert cli.main(["decode", str(asset), "-o", str(out)]) == 0
    assert "neuvol: evaluating on the CPU (no NVIDIA driver" in capsys.readouterr().err
    assert cli.main(["decode", str(asset), "-o", str(tmp_path / "b.npy"), "--device", "cpu"]) == 0
    assert capsys.readouterr().err == ""
    assert np.array_equal(read_volume(out).data, read_volume(tmp_path / "b.npy").data)
    assert cli.main(["evaluate", str(asset), str(out), "--device", "cuda"]) == 2
    assert "neuvol: error: CUDA device requested but not usable: no NVIDIA driver" in capsys.readouterr().err


class TooLarge:
    def __init__(self, asset):
        raise NeuvolError("network 128x6 F=16 is too large for the TensorCore kernel")


class OutOfMemory(FakeGpuSampler):
    closed = False

    def render(self, *_args):
        raise RuntimeError("cuMemAlloc: out of memory (CUDA_ERROR_OUT_OF_MEMORY)")

    def close(self):
        OutOfMemory.closed = True


def test_any_gpu_failure_under_auto_falls_back_once_and_frees_the_gpu(tmp_path, gpu_present, monkeypatch):
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    monkeypatch.setattr(cb, "CudaEvaluator", TooLarge)
    said = []
    s = PointSampler(asset, "auto", said.append)
    assert s.backend == "cpu" and said == ["CUDA failed: network 128x6 F=16 is too large for the TensorCore "
                                           "kernel; evaluating on the CPU"]
    with pytest.raises(NeuvolError, match="too large"):
        PointSampler(asset, "cuda")
    monkeypatch.setattr(cb, "CudaRenderer", OutOfMemory)
    said.clear()
    r = AssetRenderer(asset, "auto", said.append)
    cam = Camera.orbit(30.0, 20.0, 3.0, 40.0, 8, 8, target=(0.5, 0.5, 0.5))
    for _ in range(2):
        assert r.render(cam, resolve_tf("grayscale")).rgba.shape == (8, 8, 4)
    assert len(said) == 1 and "out of memory" in said[0] and OutOfMemory.closed and r.backend == "cpu"


class Overlaps:
    """A GPU stand-in that counts calls running at the same time (its buffers would be shared)."""

    def __init__(self, asset):
        self.inside, self.overlaps = 0, 0

    def render(self, *_args):
        self.inside += 1
        self.overlaps += self.inside > 1
        threading.Event().wait(0.005)
        self.inside -= 1
        return "frame"


def test_calls_from_several_threads_are_serialised(tmp_path, gpu_present, monkeypatch):
    monkeypatch.setattr(cb, "CudaRenderer", Overlaps)
    r = AssetRenderer(load_asset(random_asset(tmp_path / "a.nvol")), "auto")
    threads = [threading.Thread(target=lambda: [r.render(None, None) for _ in range(5)]) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert r.backend == "cuda" and r.gpu.overlaps == 0
