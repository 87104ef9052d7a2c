"""What every CUDA kernel variant is: its compile-time constants, the shared-memory layout and
the packed weight image, mirrored from cuda/fvsrn.cuh (checked against the kernel on every
compilation), and the list `neuvol cuda-check` proves.

Every network shape and mode is a compile-time constant of the kernel (a `KernelVariant`), so
the one list `check_variants()` that `neuvol cuda-check` compiles is built from the same
`KernelVariant` the runtime asks for. Both devices (the GPU and the emulated one) run these.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import BackendError, NeuvolError
from ..render.cpu_renderer import MODES
from ..util.choices import values
from ..model.config import ACTIVATIONS, NetworkConfig

GRADIENTS = ("none", "fd", "adjoint")
RENDER_MODES = values(MODES)  # NV_MODE is the index
KERNELS = ("sample", "render")
# (channels, hidden layers) the product ships and cuda-check must prove: the paper's Fig. 4 shapes
# and neuvol's default network; all with F = 16 latent features.
CHECK_SHAPES = ((32, 4), (48, 6), (128, 2), (32, 3))
CHECK_LATENT = 16
DEFAULT_ARCHS = ("sm_80", "sm_90")
WARPS = 4            # warps per block, fewer where shared memory demands it
SMEM_BUDGET = 160 * 1024  # what cuda-check proves: under the opt-in limit of sm_80 (163 KB) and sm_90 (227 KB)
RAY_BYTES = 96       # per-thread ray slot of the render kernel (cuda/render.cu:Ray)
ENTRY = {"sample": "fvsrn_sample", "render": "fvsrn_render"}
SOURCE = {"sample": "sample.cu", "render": "render.cu"}


@dataclass(frozen=True)
class KernelVariant:
    """Everything that is a compile-time constant of one kernel."""

    kernel: str
    channels: int
    hidden_layers: int
    latent_features: int
    activation: str = "snakealt"
    gradient: str = "none"
    render_mode: str = "dvr"
    fp32_accum: bool = True
    warps: int = WARPS

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise NeuvolError(f"unknown CUDA kernel {self.kernel!r}")
        if self.activation not in ACTIVATIONS:
            raise NeuvolError(f"unknown activation {self.activation!r}")
        if self.gradient not in GRADIENTS:
            raise NeuvolError(f"unknown gradient method {self.gradient!r}; choose one of {', '.join(GRADIENTS)}")
        if self.render_mode not in RENDER_MODES:
            raise NeuvolError(f"unknown render mode {self.render_mode!r}")
        if self.kernel == "render" and self.render_mode == "iso" and self.gradient == "none":
            raise NeuvolError("iso rendering shades every hit and needs a gradient method (fd or adjoint)")
        if self.channels % 16 or self.latent_features % 16 or self.hidden_layers < 1:
            raise BackendError(f"network shape {self.channels}x{self.hidden_layers} F={self.latent_features} "
                              "is not TensorCore-compatible (multiples of 16)")

    @property
    def name(self) -> str:
        mode = f"-{self.render_mode}" if self.kernel == "render" else ""
        acc = "acc32" if self.fp32_accum else "acc16"
        return (f"{self.kernel}{mode}-c{self.channels}x{self.hidden_layers}-f{self.latent_features}-"
                f"{self.activation}-{self.gradient}-{acc}-w{self.warps}")

    def defines(self) -> dict[str, int]:
        d = {
            "NV_CHANNELS": self.channels, "NV_HIDDEN": self.hidden_layers, "NV_LATENT": self.latent_features,
            "NV_ACT": ACTIVATIONS.index(self.activation), "NV_GRAD": GRADIENTS.index(self.gradient),
            "NV_FP32ACC": int(self.fp32_accum), "NV_WARPS": self.warps,
        }
        if self.channels >= 96:
            d["NV_WIDE"] = 1  # launch bounds without a minimum block count (cuda/fvsrn.cuh)
        if self.kernel == "render":
            d["NV_MODE"] = RENDER_MODES.index(self.render_mode)
        return d


def variant_for(config: NetworkConfig, kernel: str, gradient: str = "none", render_mode: str = "dvr",
                fp32_accum: bool = True, smem_limit: int = SMEM_BUDGET) -> KernelVariant:
    """The kernel the runtime compiles for an asset's network, with as many warps per block as
    `smem_limit` (the device's own per-block shared memory) allows."""
    if config.output_mode != "density":
        raise BackendError(f"the CUDA kernels predict density only, not {config.output_mode!r}")
    return fitted(KernelVariant(kernel, config.channels, config.hidden_layers, config.latent_features,
                                config.activation, gradient, render_mode, fp32_accum), smem_limit)


def fitted(v: KernelVariant, smem_limit: int = SMEM_BUDGET) -> KernelVariant:
    """v with the most warps per block (up to WARPS) whose shared memory fits `smem_limit`
    (a GPU's per-block maximum: 99 KB on RTX 30xx/40xx, 163 KB on A100, 227 KB on H100)."""
    warps = WARPS
    while warps > 1 and SmemLayout.of(replace(v, warps=warps)).dynamic_bytes > smem_limit:
        warps //= 2
    out = replace(v, warps=warps)
    if SmemLayout.of(out).dynamic_bytes > smem_limit:
        raise BackendError(f"network {v.channels}x{v.hidden_layers} F={v.latent_features} is too large for the "
                           f"TensorCore kernel: {SmemLayout.of(out).dynamic_bytes} bytes of shared memory for one "
                           f"warp, the device offers {smem_limit}")
    return out


def check_variants() -> list[KernelVariant]:
    """Every variant the product can request for the shipped shapes: all activations x gradient
    methods x render modes x accumulation precisions, point sampling and rendering."""
    out = []
    for c, layers in CHECK_SHAPES:
        for act in ACTIVATIONS:
            for acc in (True, False):
                for grad in GRADIENTS:
                    out.append(fitted(KernelVariant("sample", c, layers, CHECK_LATENT, act, grad, "dvr", acc)))
                for mode, grad in (("dvr", "none"), ("dvr", "fd"), ("dvr", "adjoint"), ("iso", "fd"), ("iso", "adjoint")):
                    out.append(fitted(KernelVariant("render", c, layers, CHECK_LATENT, act, grad, mode, acc)))
    return out


@dataclass(frozen=True)
class SmemLayout:
    blob_bytes: int      # packed weights + biases, copied to shared memory by every block
    off_affine: int
    warp_bytes: int
    network_bytes: int   # nv::SMEM_BYTES
    dynamic_bytes: int   # what a launch asks for (plus the render kernel's ray slots)

    @classmethod
    def of(cls, v: KernelVariant) -> "SmemLayout":
        c, layers, f = v.channels, v.hidden_layers, v.latent_features
        in0 = c + f
        ins = [in0] + [c] * (layers - 1)
        adjoint = v.gradient == "adjoint"
        w = sum(c * (i + 8) * 2 for i in ins) + 8 * (c + 8) * 2
        blob = w + (layers * c + 4) * 4
        affine = (4 * f if f else 4) * 4
        stage = 32 * (in0 + 8) * 2
        if adjoint:
            stage = max(stage, 32 * (in0 + 4) * 4)
        warp = stage + (layers * c * 64 if adjoint else 0)
        net = blob + affine + v.warps * warp
        dyn = net + (v.warps * 32 * RAY_BYTES if v.kernel == "render" else 0)
        return cls(blob, blob, warp, net, dyn)


def pack_blob(weights: list[np.ndarray], biases: list[np.ndarray], v: KernelVariant) -> np.ndarray:
    """uint8 image of the kernel's weight section: padded row-major float16 matrices (W_l and an
    8-row output tile) and float32 biases, in cuda/fvsrn.cuh's order."""
    c, layers = v.channels, v.hidden_layers
    parts = []
    for w in weights[:layers]:
        m = np.zeros((c, w.shape[1] + 8), np.float16)
        m[:, :w.shape[1]] = w
        parts.append(m.ravel().view(np.uint8))
    out = np.zeros((8, c + 8), np.float16)
    out[0, :c] = weights[layers][0]
    parts.append(out.ravel().view(np.uint8))
    b = np.zeros(layers * c + 4, np.float32)
    b[:layers * c] = np.concatenate([np.asarray(x, np.float16).astype(np.float32) for x in biases[:layers]])
    b[layers * c] = np.float32(np.asarray(biases[layers], np.float16)[0])
    parts.append(b.view(np.uint8))
    blob = np.concatenate(parts)
    assert blob.nbytes == SmemLayout.of(v).blob_bytes
    return blob
