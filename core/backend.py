"""Choosing where an asset is evaluated: the CUDA kernels when a GPU is usable, else the CPU.

One rule for every consumer (`neuvol render/decode/evaluate`, the Blender render and preview):
`device="cpu"` never touches CUDA; `"cuda"` insists and fails with the one-line reason; `"auto"`
takes the GPU when `cuda_status()` says it is usable and otherwise falls back with that reason.
A kernel NVRTC rejects also falls back (under "auto"), with the compiler log, because a broken
GPU path must never stop a user from getting their volume or image. Kernels compile on first
use, so the fallback happens at that call, not at construction. How a notice is shown is the
caller's business (stderr for the CLI, the status bar in Blender): it passes `notify`.
"""
from __future__ import annotations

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
            raise NeuvolError(f"--device cuda: {why}")
        notify(f"{what} on the CPU ({why})")
    return ok


class _Fallback:
    """The GPU object until a kernel fails to compile, then (under "auto") the CPU for good."""

    what = "evaluating"

    def __init__(self, asset, device: str, notify: Notify):
        self.asset, self.device, self.notify = asset, device, notify
        self.gpu = self._make_gpu() if cuda_wanted(device, notify, self.what) else None

    @property
    def backend(self) -> str:
        return "cpu" if self.gpu is None else "cuda"

    def _try_gpu(self, call: Callable):
        from .cuda_backend import CudaCompileError

        try:
            return call(self.gpu)
        except CudaCompileError as e:
            if self.device == "cuda":
                raise NeuvolError(f"--device cuda: {e}\n{e.log}") from None
            self.notify(f"CUDA kernel did not compile, {self.what} on the CPU: {e}\n{e.log}")
            self.gpu = None
            return None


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
        if self.gpu is not None:
            out = self._try_gpu(lambda g: g.render(camera, tf, settings, box_to_world, time))
            if out is not None:
                return out
        from .render import render

        box = np.eye(4) if box_to_world is None else box_to_world
        return render(self.field(time), camera, tf, settings, box, progress)
