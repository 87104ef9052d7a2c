"""Backend choice (core/backends) for decode, evaluate and render: a GPU backend when usable, the
CPU with a one-line reason otherwise, and a fallback with the compiler's log when a kernel does not
compile. Stand-in backends go through the real registry (tests/support/backends.py); the real
kernels run on the emulated device in tests/test_emulator*.py."""
from __future__ import annotations

import threading

import numpy as np
import pytest

import neuvol.core.backends.cuda_driver as driver
from neuvol.core import backends
from neuvol.core.cli import commands
from neuvol.core.asset.format import load_asset
from neuvol.core.backends import AssetRenderer, PointSampler
from neuvol.core.render.camera import Camera
from neuvol.core.errors import BackendError, DriverError, KernelCompileError, NeuvolError
from neuvol.core.evaluation.evaluator import Evaluator, decode
from neuvol.core.render.transfer import resolve_tf
from neuvol.core.volume.files import read_volume
from support.backends import fake_backend
from test_render_cli import random_asset


class FakeGpuSampler:
    """Answers 0.25 everywhere, so a result shows which backend produced it."""

    def __init__(self, asset):
        self.asset = asset

    def sample(self, u, time=None):
        return np.full(len(u), 0.25, np.float32)

    def close(self):
        pass


class BrokenKernel(FakeGpuSampler):
    def sample(self, *_args):
        raise KernelCompileError("NVRTC failed to compile sample-c16x2 for sm_90", "render.cu(1): error: boom")

    render = sample


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(driver, "cuda_status", lambda: (False, "no NVIDIA driver: libcuda.so not found"))


def test_registry_refuses_duplicates_and_lists_the_devices():
    assert backends.devices() == ("auto", "cpu", "cuda", "cuda-emulator")
    with pytest.raises(ValueError, match="registered already"):
        backends.register(backends.Backend("cuda", "CUDA", "a stand-in", lambda: (True, ""), FakeGpuSampler, FakeGpuSampler))
    with pytest.raises(NeuvolError, match="unknown device 'metal'; choose one of auto, cpu, cuda, cuda-emulator"):
        backends.choose("metal")


def test_cpu_device_never_asks_a_backend(tmp_path, monkeypatch):
    monkeypatch.setattr(driver, "cuda_status", lambda: pytest.fail("cuda_status called for --device cpu"))
    s = PointSampler(load_asset(random_asset(tmp_path / "a.nvol")), "cpu")
    assert s.backend == "cpu"


def test_auto_without_gpu_says_why_and_matches_the_evaluator(tmp_path, no_gpu):
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    said = []
    s = PointSampler(asset, "auto", said.append)
    assert s.backend == "cpu" and said == ["evaluating on the CPU (no NVIDIA driver: libcuda.so not found)"]
    u = np.random.default_rng(0).random((100, 3), dtype=np.float32)
    assert np.array_equal(s.sample(u), Evaluator(asset).sample(u))
    with pytest.raises(NeuvolError, match="cuda requested but not usable: no NVIDIA driver"):
        PointSampler(asset, "cuda")


def test_auto_never_picks_the_emulator(tmp_path, no_gpu, monkeypatch):
    import neuvol.core.backends.cuda_emulator as emulator

    monkeypatch.setattr(emulator, "emulator_status", lambda: pytest.fail("auto asked the emulator"))
    assert PointSampler(load_asset(random_asset(tmp_path / "a.nvol")), "auto").backend == "cpu"


def test_gpu_sampler_is_used_when_present(tmp_path):
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    with fake_backend(sampler=FakeGpuSampler) as name:
        s = PointSampler(asset, "auto")
        assert s.backend == name
        lo, hi = asset.value_range
        assert np.allclose(decode(asset, (4, 3, 2), sampler=s), lo + 0.25 * (hi - lo))


def test_compile_error_falls_back_with_the_log_or_fails_when_named(tmp_path):
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    u = np.random.default_rng(1).random((50, 3), dtype=np.float32)
    with fake_backend(sampler=BrokenKernel, renderer=BrokenKernel) as name:
        said = []
        s = PointSampler(asset, "auto", said.append)
        assert np.array_equal(s.sample(u), Evaluator(asset).sample(u))
        assert s.backend == "cpu" and "error: boom" in said[0] and said[0].startswith("kernel did not compile")
        with pytest.raises(BackendError, match="kernel did not compile: NVRTC failed"):
            PointSampler(asset, name).sample(u)
        said.clear()
        r = AssetRenderer(asset, "auto", said.append)
        cam = Camera.orbit(30.0, 20.0, 3.0, 40.0, 8, 8, target=(0.5, 0.5, 0.5))
        img = r.render(cam, resolve_tf("grayscale"), None, np.eye(4), None)
        assert img.rgba.shape == (8, 8, 4) and r.backend == "cpu" and "rendering on the CPU" in said[0]


def test_a_python_bug_in_the_gpu_path_is_not_papered_over(tmp_path):
    class Buggy(FakeGpuSampler):
        def sample(self, *_args):
            raise TypeError("a bug, not a GPU failure")

    with fake_backend(sampler=Buggy):
        s = PointSampler(load_asset(random_asset(tmp_path / "a.nvol")), "auto")
        with pytest.raises(TypeError, match="a bug"):
            s.sample(np.zeros((4, 3), np.float32))


def test_decode_and_evaluate_cli_take_a_device(tmp_path, capsys, no_gpu):
    asset = random_asset(tmp_path / "a.nvol")
    out = tmp_path / "a.npy"
    assert commands.main(["decode", str(asset), "-o", str(out)]) == 0
    assert "neuvol: evaluating on the CPU (no NVIDIA driver" in capsys.readouterr().err
    assert commands.main(["decode", str(asset), "-o", str(tmp_path / "b.npy"), "--device", "cpu"]) == 0
    assert capsys.readouterr().err == ""
    assert np.array_equal(read_volume(out).data, read_volume(tmp_path / "b.npy").data)
    assert commands.main(["evaluate", str(asset), str(out), "--device", "cuda"]) == 2
    assert "neuvol: error: cuda requested but not usable: no NVIDIA driver" in capsys.readouterr().err


class TooLarge:
    def __init__(self, asset):
        raise BackendError("network 128x6 F=16 is too large for the TensorCore kernel")


class OutOfMemory(FakeGpuSampler):
    closed = False

    def render(self, *_args):
        raise DriverError("cuMemAlloc", "CUDA_ERROR_OUT_OF_MEMORY", "out of memory")

    def close(self):
        OutOfMemory.closed = True


def test_any_gpu_failure_under_auto_falls_back_once_and_frees_the_gpu(tmp_path):
    asset = load_asset(random_asset(tmp_path / "a.nvol"))
    with fake_backend(sampler=TooLarge, renderer=OutOfMemory) as name:
        said = []
        s = PointSampler(asset, "auto", said.append)
        assert s.backend == "cpu" and said == ["GPU path failed: network 128x6 F=16 is too large for the TensorCore "
                                               "kernel; evaluating on the CPU"]
        with pytest.raises(BackendError, match="too large"):
            PointSampler(asset, name)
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


def test_calls_from_several_threads_are_serialised(tmp_path):
    with fake_backend(renderer=Overlaps) as name:
        r = AssetRenderer(load_asset(random_asset(tmp_path / "a.nvol")), "auto")
        threads = [threading.Thread(target=lambda: [r.render(None, None) for _ in range(5)]) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert r.backend == name and r.gpu.overlaps == 0


def test_the_warps_per_block_follow_the_devices_shared_memory():
    """RTX 30xx/40xx offer 99 KB per block, A100 163 KB, H100 227 KB: a variant gets as many warps
    as the device allows (a fixed 160 KB gave the 2x128 marcher 4 warps, 128 KB, which a 99 KB
    GPU cannot launch, so auto fell back to the CPU where one warp fits)."""
    from neuvol.core.backends.cuda_variants import KernelVariant, SmemLayout, fitted

    v = KernelVariant("render", 128, 2, 16, gradient="fd")
    assert fitted(v, 99 * 1024).warps == 1 and fitted(v, 163 * 1024).warps == 4
    assert SmemLayout.of(fitted(v, 99 * 1024)).dynamic_bytes <= 99 * 1024
    with pytest.raises(BackendError, match="too large for the TensorCore kernel"):
        fitted(KernelVariant("render", 128, 2, 16, gradient="adjoint"), 99 * 1024)  # 115 KB for one warp
