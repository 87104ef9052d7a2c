"""Choosing where an asset is evaluated: the CUDA kernels when a GPU is usable, else the CPU.

One rule for every consumer (`neuvol render/decode/evaluate`, the Blender render, preview and
decode): `device="cpu"` never touches CUDA; `"cuda"` insists and fails with the one-line reason;
`"auto"` takes the GPU when `cuda_status()` says it is usable and otherwise falls back with that
reason. Under "auto" anything that stops the GPU path later also falls back, for good, with one
notice: a kernel NVRTC rejects (with the compiler log), a network too large for the TensorCore
kernel, a driver error such as running out of GPU memory. A broken GPU path must never stop a
user from getting their volume or image. Kernels compile on first use, so that fallback happens
at that call, not at construction. How a notice is shown is the caller's business (stderr for
the CLI, the console in Blender): it passes `notify`.

Each object serialises its calls with a lock: the GPU objects reuse their device buffers between
calls, and Blender renders previews of one object from several viewports' worker threads.
"""
from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from .errors import NeuvolError

DEVICES = ("auto", "cpu", "cuda")
DEVICE_HELP = "where the asset is evaluated: cuda, cpu, or auto (the GPU when one is usable, else the CPU with a notice)"
Notify = Callable[[str], None]


def _quiet(_message: str) -> None:
    pass


def cuda_wanted(device: str, notify: Notify = _quiet, what: str = "evaluating") -> bool:
    """Whether to use CUDA for `device`; raises for "cuda" without a usable GPU."""
    if device not in DEVICES:
        raise NeuvolError(f"unknown device {device!r}; choose one of {', '.join(DEVICES)}")
    if device == "cpu":
        return False
    from .cuda_backend import cuda_status

    ok, why = cuda_status()
    if not ok:
        if device == "cuda":
            raise NeuvolError(f"CUDA device requested but not usable: {why}")
        notify(f"{what} on the CPU ({why})")
    return ok


def _gpu_failure(e: Exception) -> tuple[str, str] | None:
    """(one-line reason, log) for an exception that means "this GPU path cannot do it", else None."""
    from .cuda_backend import CudaCompileError, CudaUnavailable

    if isinstance(e, CudaCompileError):
        return f"CUDA kernel did not compile: {e}", e.log
    if isinstance(e, (CudaUnavailable, NeuvolError, RuntimeError)):
        return f"CUDA failed: {e}", ""
    return None


class _Fallback:
    """The GPU object until the GPU path fails, then (under "auto") the CPU for good."""

    what = "evaluating"

    def __init__(self, asset, device: str, notify: Notify):
        self.asset, self.device, self.notify = asset, device, notify
        self.lock = threading.RLock()  # close() also runs inside a failing call
        self.gpu = None
        if cuda_wanted(device, notify, self.what):
            self.gpu = self._try_gpu(lambda _: self._make_gpu())

    @property
    def backend(self) -> str:
        return "cpu" if self.gpu is None else "cuda"

    def _try_gpu(self, call: Callable):
        """call(gpu), or None after switching to the CPU when the GPU path fails under "auto"."""
        try:
            return call(self.gpu)
        except Exception as e:  # noqa: BLE001 - sorted by _gpu_failure, anything else re-raised
            failure = _gpu_failure(e)
            if failure is None:
                raise
            reason, log = failure
            if self.device == "cuda":
                raise NeuvolError(reason + (f"\n{log}" if log else "")) from None
            self.notify(f"{reason}; {self.what} on the CPU" + (f"\n{log}" if log else ""))
            self.close()
            return None

    def close(self) -> None:
        """Free the GPU's memory now (it is not garbage collected); the CPU path stays usable.
        Waits for a call in progress on another thread."""
        with self.lock:
            if self.gpu is not None:
                gpu, self.gpu = self.gpu, None
                try:
                    gpu.close()
                except Exception:  # noqa: BLE001 - a dead context has nothing left to free
                    pass


class PointSampler(_Fallback):
    """`sample(u, time)`: normalised density in [0, 1] at u (N, 3), from the CUDA point-sampling
    kernel or the CPU evaluator (core/evaluator.Evaluator), which agree to 1e-2 of the range."""

    def __init__(self, asset, device: str = "auto", notify: Notify = _quiet):
        from .evaluator import Evaluator

        self.cpu = Evaluator(asset)
        super().__init__(asset, device, notify)

    def _make_gpu(self):
        from .cuda_backend import CudaEvaluator

        return CudaEvaluator(self.asset)

    def sample(self, u: np.ndarray, time: float | None = None) -> np.ndarray:
        with self.lock:
            if self.gpu is not None:
                out = self._try_gpu(lambda g: g.sample(u, time))
                if out is not None:
                    return out
            return self.cpu.sample(u, time)


class AssetRenderer(_Fallback):
    """`render(camera, tf, settings, box_to_world, time)` of an asset: the fused CUDA marcher or
    core/render.render over an AssetField (docs/rendering.md defines both)."""

    what = "rendering"

    def __init__(self, asset, device: str = "auto", notify: Notify = _quiet):
        super().__init__(asset, device, notify)
        self._field = None

    def _make_gpu(self):
        from .cuda_backend import CudaRenderer

        return CudaRenderer(self.asset)

    def field(self, time: float | None):
        from .evaluator import AssetField

        if self._field is None or self._field.time != time:
            self._field = AssetField(self.asset, time)
        return self._field

    def render(self, camera, tf, settings=None, box_to_world=None, time: float | None = None, progress=None):
        """RenderResult; `progress` (CPU only: the GPU frame is one launch) as in core/render.render."""
        with self.lock:
            if self.gpu is not None:
                out = self._try_gpu(lambda g: g.render(camera, tf, settings, box_to_world, time))
                if out is not None:
                    return out
            from .render import render

            box = np.eye(4) if box_to_world is None else box_to_world
            return render(self.field(time), camera, tf, settings, box, progress)
