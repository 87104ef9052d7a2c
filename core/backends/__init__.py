"""Where an asset is evaluated: the CPU, or a GPU backend from one registry.

Backends (`Backend`: a name, a `status()` that says whether it is usable and why not, and
factories for a point sampler and a renderer of an asset) are registered by name, once:
"cuda" (the NVIDIA GPU through the driver API) and "cuda-emulator" (the same kernels compiled as
C++ and run on the CPU: a check of the GPU path on any machine, never chosen by "auto"); the
Blender add-on adds "gpu" (the GLSL marcher on Blender's GPU module, any vendor), which renders
only (point sampling stays on the CPU) and only on Blender's main thread (`main_thread`).

One rule for every consumer (`neuvol render/decode/evaluate`, the Blender render, preview and
decode): `device="cpu"` never touches a GPU backend; a backend's name insists and fails with the
one-line reason; `"auto"` takes the first automatic backend that is usable and otherwise falls
back with its reason. Under "auto" a `BackendError` later (a kernel the compiler rejects, a
network too large for the kernel, a driver error such as running out of GPU memory, an emulator
fault) also falls back, for good, with one notice; any other exception is a bug and propagates.
Kernels compile on first use, so that fallback happens at that call, not at construction. How a
notice is shown is the caller's business (stderr for the CLI, the console in Blender).

Each object serialises its calls with a lock: the GPU objects reuse their device buffers between
calls, and Blender renders previews of one object from several viewports' worker threads.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import BackendError, BackendUnavailable, KernelCompileError, NeuvolError
from ..render.cpu_renderer import render as cpu_render
from ..util.choices import Choice, help_text, values
from . import cuda_driver, cuda_emulator
from .cuda_frontend import GpuEvaluator, GpuRenderer

Notify = Callable[[str], None]


@dataclass(frozen=True)
class Backend:
    name: str
    label: str                              # what a menu shows (Blender's Render Device)
    description: str                        # what it is, for help texts and tooltips
    status: Callable[[], tuple[bool, str]]  # (usable, description or the reason it is not)
    sampler: Callable[[object], object] | None  # asset -> object with sample(u, time), close(); None: CPU
    renderer: Callable[[object], object]    # asset -> object with render(camera, tf, settings, box, time), close()
    automatic: bool = True                  # whether "auto" may choose it
    main_thread: bool = False               # its objects must be called on the thread that owns the GPU context
    auto_status: Callable[[], tuple[bool, str]] | None = None  # whether "auto" should take it (default: status)


_REGISTRY: dict[str, Backend] = {}


def register(backend: Backend, first: bool = False) -> None:
    """Add a backend; `first` puts it ahead of the others for "auto" (tests' stand-ins)."""
    if backend.name in _REGISTRY or backend.name in ("auto", "cpu"):
        raise ValueError(f"a backend named {backend.name!r} is registered already")
    items = list(_REGISTRY.items())
    _REGISTRY.clear()
    if first:
        _REGISTRY[backend.name] = backend
    _REGISTRY.update(items)
    if not first:
        _REGISTRY[backend.name] = backend


def unregister(name: str) -> None:
    _REGISTRY.pop(name)


CPU = Choice("cpu", "CPU", "Always the CPU evaluator and renderer")


def device_choices(*unregistered: Backend, checks: bool = True) -> tuple[Choice, ...]:
    """auto, cpu and every backend (the registered ones, then `unregistered` ones a caller is
    about to register, as the Blender add-on's "gpu"), as the choices a user picks from.
    `checks`: also the backends "auto" never takes (the emulated CUDA device)."""
    backends = [b for b in (*_REGISTRY.values(), *(b for b in unregistered if b.name not in _REGISTRY))
                if checks or b.automatic]
    automatic = " or ".join(b.label for b in backends if b.automatic)
    auto = Choice("auto", "Auto", f"{automatic or 'A GPU backend'} when usable here, else the CPU with a notice why")
    return (auto, CPU, *(Choice(b.name, b.label, b.description) for b in backends))


def devices() -> tuple[str, ...]:
    """What `--device` accepts: auto, cpu and every registered backend."""
    return values(device_choices())


def device_help() -> str:
    return "where the asset is evaluated: " + help_text(device_choices())


def _quiet(_message: str) -> None:
    pass


def choose(device: str, notify: Notify = _quiet, what: str = "evaluating", sampling: bool = False) -> Backend | None:
    """The backend for `device`, or None for the CPU; raises when a named backend is not usable.
    `sampling`: for point sampling, which a render-only backend leaves to the CPU (with a notice)."""
    if device == "cpu":
        return None
    if device != "auto":
        backend = _REGISTRY.get(device)
        if backend is None:
            raise NeuvolError(f"unknown device {device!r}; choose one of {', '.join(devices())}")
        ok, why = backend.status()
        if not ok:
            raise BackendUnavailable(f"{device} requested but not usable: {why}")
        if sampling and backend.sampler is None:
            notify(f"{what} on the CPU ({device} renders only)")
            return None
        return backend
    reasons = []
    for backend in _REGISTRY.values():
        if not backend.automatic or (sampling and backend.sampler is None):
            continue
        ok, why = (backend.auto_status or backend.status)()
        if ok:
            return backend
        reasons.append(why)
    notify(f"{what} on the CPU ({'; '.join(reasons) or 'no GPU backend'})")
    return None


def _gpu_failure(e: Exception) -> tuple[str, str] | None:
    """(one-line reason, log) for an exception that means "this GPU path cannot do it", else None."""
    if isinstance(e, KernelCompileError):
        return f"kernel did not compile: {e}", e.log
    if isinstance(e, BackendError):
        return f"GPU path failed: {e}", ""
    return None


class _Fallback:
    """The GPU object until the GPU path fails, then (under "auto") the CPU for good."""

    what = "evaluating"
    sampling = False

    def __init__(self, asset, device: str, notify: Notify):
        self.asset, self.device, self.notify = asset, device, notify
        self.lock = threading.RLock()  # close() also runs inside a failing call
        self.gpu = None
        self._backend = choose(device, notify, self.what, sampling=self.sampling)
        if self._backend is not None:
            self.gpu = self._try_gpu(lambda _: self._make_gpu(self._backend))

    @property
    def backend(self) -> str:
        return "cpu" if self.gpu is None else self._backend.name

    @property
    def main_thread(self) -> bool:
        """Whether calls must come from the thread that owns Blender's GPU context."""
        return self.gpu is not None and self._backend.main_thread

    def _try_gpu(self, call: Callable):
        """call(gpu), or None after switching to the CPU when the GPU path fails under "auto"."""
        try:
            return call(self.gpu)
        except Exception as e:  # noqa: BLE001 - sorted by _gpu_failure, anything else re-raised
            failure = _gpu_failure(e)
            if failure is None:
                raise
            reason, log = failure
            if self.device != "auto":
                raise BackendError(reason + (f"\n{log}" if log else "")) from None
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
                except BackendError:  # a dead context has nothing left to free
                    pass


class PointSampler(_Fallback):
    """`sample(u, time)`: normalised density in [0, 1] at u (N, 3), from the point-sampling kernel
    or the CPU evaluator (core/evaluation/evaluator.Evaluator), which agree to 1e-2 of the range."""

    sampling = True

    def __init__(self, asset, device: str = "auto", notify: Notify = _quiet):
        from ..evaluation.evaluator import Evaluator  # numba: loaded with the first evaluation

        self.cpu = Evaluator(asset)
        super().__init__(asset, device, notify)

    def _make_gpu(self, backend: Backend):
        return backend.sampler(self.asset)

    def sample(self, u: np.ndarray, time: float | None = None) -> np.ndarray:
        with self.lock:
            if self.gpu is not None:
                out = self._try_gpu(lambda g: g.sample(u, time))
                if out is not None:
                    return out
            return self.cpu.sample(u, time)


class AssetRenderer(_Fallback):
    """`render(camera, tf, settings, box_to_world, time)` of an asset: the fused ray-marching
    kernel or core/render/cpu_renderer.render over an AssetField (docs/rendering.md defines both)."""

    what = "rendering"

    def __init__(self, asset, device: str = "auto", notify: Notify = _quiet):
        super().__init__(asset, device, notify)
        self._field = None

    def _make_gpu(self, backend: Backend):
        return backend.renderer(self.asset)

    def field(self, time: float | None):
        from ..evaluation.evaluator import AssetField  # numba: loaded with the first CPU render

        if self._field is None or self._field.time != time:
            self._field = AssetField(self.asset, time)
        return self._field

    def render(self, camera, tf, settings=None, box_to_world=None, time: float | None = None, progress=None):
        """RenderResult; `progress` (CPU only: the GPU frame is one launch) as in core/render/cpu_renderer.render."""
        with self.lock:
            if self.gpu is not None:
                out = self._try_gpu(lambda g: g.render(camera, tf, settings, box_to_world, time))
                if out is not None:
                    return out
            box = np.eye(4) if box_to_world is None else box_to_world
            return cpu_render(self.field(time), camera, tf, settings, box, progress)

    def march(self, camera, tf, settings=None, box_to_world=None, time: float | None = None, slot=None):
        """The frame left on the GPU for drawing (the "gpu" backend's `march`), or None where the
        backend has none (the CPU, CUDA) or has just fallen back: then use render(). Frames of
        one `slot` (e.g. one viewport's preview of one placement) reuse their textures: the
        previous frame of that slot is overwritten, other slots' are not."""
        with self.lock:
            if self.gpu is None or not hasattr(self.gpu, "march"):
                return None
            return self._try_gpu(lambda g: g.march(camera, tf, settings, box_to_world, time, slot))


def _on(device_factory):
    """Sampler and renderer factories of the GPU front-ends (core/backends/cuda_frontend.py) on a device."""
    return (lambda asset: GpuEvaluator(asset, device_factory())), (lambda asset: GpuRenderer(asset, device_factory()))


# The modules' functions are looked up at each call, so a test can stand in for the driver.
register(Backend("cuda", "CUDA", "The CUDA ray marcher and point sampler on an NVIDIA GPU; an error when it is "
                 "not usable", lambda: cuda_driver.cuda_status(), *_on(lambda: cuda_driver.shared_device())))
register(Backend("cuda-emulator", "CUDA Emulator", "The CUDA kernels compiled as C++ and run on the CPU: slow, "
                 "a check of the GPU path on any machine", lambda: cuda_emulator.emulator_status(),
                 *_on(lambda: cuda_emulator.shared_device()), automatic=False))
