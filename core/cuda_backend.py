"""CUDA backend: NVRTC compilation of the kernels in cuda/, an on-disk cubin cache, and driver-API
module loading, textures and launches (cuda-python's `cuda.bindings`, no nvcc, no CUDA headers).

Every network shape and mode is a compile-time constant of the kernel (a `KernelVariant`), so
the one list `check_variants()` that `neuvol cuda-check` compiles is built from the same
`KernelVariant` the runtime asks for. Compiled images are cached under
$NEUVOL_CACHE_DIR or $XDG_CACHE_HOME/neuvol/cuda (default ~/.cache/neuvol/cuda), keyed by the
kernel sources, the options, the architecture and the NVRTC version.

The shared-memory layout and the kernel parameter structs are mirrored here; both mirrors are
checked against values the kernel embeds in its PTX (`nv_layout`, `nv_params_size`) on every
compilation, so a drift fails loudly instead of corrupting a launch.
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import time as _time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_write_bytes
from .config import ACTIVATIONS, NetworkConfig
from .errors import NeuvolError
from .evaluator import time_weights

CUDA_DIR = Path(__file__).resolve().parent.parent / "cuda"
GRADIENTS = ("none", "fd", "adjoint")
RENDER_MODES = ("dvr", "iso")
KERNELS = ("sample", "render")
# (channels, hidden layers) the product ships and cuda-check must prove: the paper's Fig. 4 shapes
# and neuvol's default network; all with F = 16 latent features.
CHECK_SHAPES = ((32, 4), (48, 6), (128, 2), (32, 3))
CHECK_LATENT = 16
DEFAULT_ARCHS = ("sm_80", "sm_90")
WARPS = 4            # warps per block, fewer where shared memory demands it
SMEM_BUDGET = 160 * 1024  # per block: under the opt-in limit of sm_80 (163 KB) and sm_90 (227 KB)
RAY_BYTES = 96       # per-thread ray slot of the render kernel (cuda/render.cu:Ray)
_ENTRY = {"sample": "fvsrn_sample", "render": "fvsrn_render"}
_SOURCE = {"sample": "sample.cu", "render": "render.cu"}


class CudaUnavailable(Exception):
    """No usable CUDA (no bindings, no driver, no GPU); str() is the one-line reason."""


class CudaCompileError(RuntimeError):
    """NVRTC rejected a kernel; `log` holds the compiler's full output."""

    def __init__(self, message: str, log: str):
        super().__init__(message)
        self.log = log


# --------------------------------------------------------------------------------------------
# Variants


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
            raise NeuvolError(f"network shape {self.channels}x{self.hidden_layers} F={self.latent_features} "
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
                fp32_accum: bool = True) -> KernelVariant:
    """The kernel the runtime compiles for an asset's network."""
    if config.output_mode != "density":
        raise NeuvolError(f"the CUDA kernels predict density only, not {config.output_mode!r}")
    return fitted(KernelVariant(kernel, config.channels, config.hidden_layers, config.latent_features,
                                config.activation, gradient, render_mode, fp32_accum))


def fitted(v: KernelVariant) -> KernelVariant:
    """v with the most warps per block (up to WARPS) whose shared memory fits SMEM_BUDGET."""
    warps = WARPS
    while warps > 1 and SmemLayout.of(replace(v, warps=warps)).dynamic_bytes > SMEM_BUDGET:
        warps //= 2
    out = replace(v, warps=warps)
    if SmemLayout.of(out).dynamic_bytes > SMEM_BUDGET:
        raise NeuvolError(f"network {v.channels}x{v.hidden_layers} F={v.latent_features} is too large for the "
                          f"TensorCore kernel ({SmemLayout.of(out).dynamic_bytes} bytes of shared memory per warp)")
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


# --------------------------------------------------------------------------------------------
# Shared-memory layout and weight packing (mirror of cuda/fvsrn.cuh)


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


# --------------------------------------------------------------------------------------------
# NVRTC compilation and the cache


@dataclass
class CompiledKernel:
    variant: KernelVariant
    arch: str
    cubin: bytes
    ptx: str
    log: str
    registers: int
    spill_stores: int
    spill_loads: int
    stack_bytes: int
    static_smem: int
    seconds: float
    cached: bool

    @property
    def dynamic_smem(self) -> int:
        return SmemLayout.of(self.variant).dynamic_bytes

    @property
    def tensor_cores(self) -> bool:
        return "mma.sync" in self.ptx or "wmma.mma" in self.ptx

    def summary(self) -> dict:
        return {"variant": self.variant.name, "arch": self.arch, "registers": self.registers,
                "spill_stores": self.spill_stores, "spill_loads": self.spill_loads,
                "stack_bytes": self.stack_bytes, "static_smem": self.static_smem,
                "dynamic_smem": self.dynamic_smem, "tensor_cores": self.tensor_cores,
                "seconds": round(self.seconds, 3), "cached": self.cached}


def _nvrtc():
    try:
        from cuda.bindings import nvrtc
    except ImportError as e:
        raise CudaUnavailable(f"cuda-bindings is not installed ({e}); pip install 'neuvol[cuda]'") from None
    try:
        nvrtc.nvrtcVersion()
    except Exception as e:  # noqa: BLE001 - the loader raises several types
        raise CudaUnavailable(f"NVRTC cannot be loaded: {str(e).splitlines()[0]}") from None
    return nvrtc


def nvrtc_version() -> str:
    nv = _nvrtc()
    _, major, minor = nv.nvrtcVersion()
    return f"{major}.{minor}"


def cache_dir() -> Path:
    if os.environ.get("NEUVOL_CACHE_DIR"):
        return Path(os.environ["NEUVOL_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "neuvol" / "cuda"


def _sources() -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(CUDA_DIR.glob("*.cu*"))}


# ptxas's register allocation for the wide networks reacts to the launch bounds and the register
# cap in ways no single rule satisfies for every variant, so a variant that spills with the
# default is recompiled with the alternatives and the first clean (else the least spilling)
# image is kept (and cached): "default" (cuda/fvsrn.cuh's width rule), "flip" (the other launch
# bounds), "maxreg" (default plus -maxrregcount=255).
REG_CHOICES = ("default", "flip", "maxreg")


def _options(v: KernelVariant, arch: str, choice: str = "default") -> list[str]:
    opts = [f"-arch={arch}", "-std=c++17", "--ptxas-options=-v", f"-I{CUDA_DIR}"]
    defines = v.defines()
    if choice == "flip":
        if "NV_WIDE" in defines:
            del defines["NV_WIDE"]
        else:
            defines["NV_WIDE"] = 1
    if choice == "maxreg":
        opts.append("-maxrregcount=255")
    return opts + [f"-D{k}={val}" for k, val in defines.items()]


def _cache_key(v: KernelVariant, arch: str, sources: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name, data in sources.items():
        h.update(name.encode() + b"\0" + hashlib.sha256(data).digest())
    h.update(json.dumps({"opts": [_options(v, arch, c) for c in REG_CHOICES], "nvrtc": nvrtc_version(),
                         "entry": _ENTRY[v.kernel]}).encode())
    return h.hexdigest()[:40]




def _ptx_constant(ptx: str, name: str) -> list[int]:
    """u64 values of an initialised `.const` array in PTX (emitted as bytes or as .u64)."""
    m = re.search(rf"\.const \.align \d+ \.(b8|u64|b64) {name}(?:\[\d+\])? = \{{?([0-9, ]+)\}}?;", ptx)
    if not m:
        raise RuntimeError(f"{name} not found in the PTX")
    vals = [int(x) for x in m.group(2).split(",")]
    if m.group(1) == "b8":
        raw = bytes(vals) + bytes((-len(vals)) % 8)
        return list(np.frombuffer(raw, dtype="<u8").astype(int))
    return vals


def _check_mirrors(v: KernelVariant, ptx: str) -> None:
    lay = SmemLayout.of(v)
    got = _ptx_constant(ptx, "nv_layout")
    want = [lay.blob_bytes, lay.off_affine, lay.warp_bytes, lay.network_bytes]
    if got[:4] != want:
        raise RuntimeError(f"{v.name}: shared-memory layout mirror {want} != kernel {got[:4]}")
    size = _ptx_constant(ptx, "nv_params_size")[0]
    mirror = ctypes.sizeof(params_struct(v))
    if size != mirror:
        raise RuntimeError(f"{v.name}: parameter struct mirror is {mirror} bytes, the kernel's {size}")


def _parse_log(log: str) -> dict:
    def grab(pattern: str) -> int:
        m = re.search(pattern, log)
        return int(m.group(1)) if m else 0

    return {"registers": grab(r"Used (\d+) registers"), "spill_stores": grab(r"(\d+) bytes spill stores"),
            "spill_loads": grab(r"(\d+) bytes spill loads"), "stack_bytes": grab(r"(\d+) bytes stack frame"),
            "static_smem": grab(r"(\d+) bytes smem")}


def _nvrtc_compile(nv, v: KernelVariant, arch: str, sources: dict[str, bytes], choice: str) -> tuple[bytes, str, str]:
    src = sources[_SOURCE[v.kernel]]
    err, prog = nv.nvrtcCreateProgram(src, _SOURCE[v.kernel].encode(), 0, [], [])
    opts = [o.encode() for o in _options(v, arch, choice)]
    try:
        (res,) = nv.nvrtcCompileProgram(prog, len(opts), opts)
        _, n = nv.nvrtcGetProgramLogSize(prog)
        buf = b" " * n
        nv.nvrtcGetProgramLog(prog, buf)
        log = buf.rstrip(b"\0 ").decode(errors="replace")
        if res != nv.nvrtcResult.NVRTC_SUCCESS:
            raise CudaCompileError(f"NVRTC failed to compile {v.name} for {arch}", log)
        _, n = nv.nvrtcGetCUBINSize(prog)
        cubin = b" " * n
        nv.nvrtcGetCUBIN(prog, cubin)
        _, n = nv.nvrtcGetPTXSize(prog)
        ptxb = b" " * n
        nv.nvrtcGetPTX(prog, ptxb)
        return cubin, ptxb.rstrip(b"\0").decode(), log
    finally:
        nv.nvrtcDestroyProgram(prog)


def compile_variant(v: KernelVariant, arch: str, use_cache: bool = True) -> CompiledKernel:
    """Compile (or load from the cache) one variant for `arch` (e.g. "sm_90"); needs no GPU."""
    nv = _nvrtc()
    if not re.fullmatch(r"sm_\d+[af]?", arch):
        raise NeuvolError(f"architecture must look like sm_90, got {arch!r}")
    sources = _sources()
    key = _cache_key(v, arch, sources)
    cdir = cache_dir()
    meta_path = cdir / f"{key}.json"
    if use_cache and meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
            cubin = (cdir / f"{key}.cubin").read_bytes()
            ptx = (cdir / f"{key}.ptx").read_text()
            return CompiledKernel(v, arch, cubin, ptx, meta["log"], **_parse_log(meta["log"]),
                                  seconds=meta["seconds"], cached=True)
        except (OSError, ValueError, KeyError):
            pass  # a damaged entry is recompiled and overwritten
    start = _time.perf_counter()
    best = None
    for choice in REG_CHOICES:
        cubin, ptx, log = _nvrtc_compile(nv, v, arch, sources, choice)
        info = _parse_log(log)
        cost = info["spill_stores"] + info["spill_loads"] + info["stack_bytes"]
        if best is None or cost < best[0]:
            best = (cost, cubin, ptx, log)
        if cost == 0:
            break
    _, cubin, ptx, log = best
    seconds = _time.perf_counter() - start
    _check_mirrors(v, ptx)
    if use_cache:
        try:
            cdir.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(cdir / f"{key}.cubin", cubin)
            atomic_write_bytes(cdir / f"{key}.ptx", ptx.encode())
            atomic_write_bytes(meta_path, json.dumps({"variant": v.name, "arch": arch, "log": log, "seconds": seconds}).encode())
        except OSError:
            pass  # an unwritable cache only costs a recompilation next time
    return CompiledKernel(v, arch, cubin, ptx, log, **_parse_log(log), seconds=seconds, cached=False)


# --------------------------------------------------------------------------------------------
# Kernel parameter structs (mirrors of cuda/sample.cu:SampleParams, cuda/render.cu:RenderParams)

_P = ctypes.c_uint64


def _latent_struct(ntex: int):
    class Latent(ctypes.Structure):
        _fields_ = [("tex", ctypes.c_uint64 * (2 * ntex)), ("wkey", ctypes.c_float), ("time", ctypes.c_float)]

    return Latent


_STRUCTS: dict[tuple[str, int], type] = {}


def params_struct(v: KernelVariant) -> type:
    ntex = max(v.latent_features // 4, 1)
    key = (v.kernel, ntex)
    if key in _STRUCTS:
        return _STRUCTS[key]
    latent = _latent_struct(ntex)
    f, i, d = ctypes.c_float, ctypes.c_int, ctypes.c_double
    if v.kernel == "sample":
        fields = [("lat", latent), ("blob", _P), ("affine", _P), ("positions", _P), ("density", _P),
                  ("gradient", _P), ("n", i), ("res", i * 3), ("fd_h", f * 3), ("pad", i)]
    else:
        fields = [("lat", latent), ("blob", _P), ("affine", _P), ("tf", _P), ("tf_slope", _P), ("skip", _P),
                  ("rgba", _P), ("depth", _P), ("inv_pv", d * 16), ("inv_box", d * 16), ("box", d * 16),
                  ("view_row", d * 4), ("width", i), ("height", i), ("tf_res", i), ("brick", i),
                  ("bricks", i * 3), ("res", i * 3), ("dims", f * 3), ("step", f), ("alpha_scale", f),
                  ("early_termination", f), ("depth_threshold", f), ("iso", f), ("iso_steps", i),
                  ("shading", i), ("ka", f), ("kd", f), ("ks", f), ("shininess", f), ("iso_rgb", f * 3),
                  ("inv_box3", f * 9), ("pad", i)]
    cls = type(f"{v.kernel.capitalize()}Params{ntex}", (ctypes.Structure,), {"_fields_": fields})
    _STRUCTS[key] = cls
    return cls


# --------------------------------------------------------------------------------------------
# The device (driver API)


def _drv():
    try:
        from cuda.bindings import driver
    except ImportError as e:
        raise CudaUnavailable(f"cuda-bindings is not installed ({e}); pip install 'neuvol[cuda]'") from None
    return driver


def _ck(result, what: str):
    drv = _drv()
    err, rest = result[0], result[1:]
    if err != drv.CUresult.CUDA_SUCCESS:
        _, msg = drv.cuGetErrorString(err)
        raise RuntimeError(f"{what}: {msg.decode() if isinstance(msg, bytes) else msg} ({err.name})")
    return rest[0] if len(rest) == 1 else (rest or None)


def cuda_status() -> tuple[bool, str]:
    """(usable, one-line description or reason) without raising."""
    try:
        _nvrtc()
        drv = _drv()
        try:
            (err,) = drv.cuInit(0)
        except Exception as e:  # noqa: BLE001 - the driver loader raises its own types
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            if "found" in msg:  # the loader's multi-sentence "cannot be found via system search ..."
                msg = "libcuda not found"
            return False, f"no NVIDIA driver: {msg}"
        if err != drv.CUresult.CUDA_SUCCESS:
            return False, f"CUDA driver initialisation failed ({err.name})"
        count = _ck(drv.cuDeviceGetCount(), "cuDeviceGetCount")
        if count < 1:
            return False, "no CUDA GPU found"
        dev = _ck(drv.cuDeviceGet(0), "cuDeviceGet")
        name = _ck(drv.cuDeviceGetName(64, dev), "cuDeviceGetName")
        name = name.split(b"\0")[0].decode()
        return True, f"{name} ({device_arch(dev)})"
    except CudaUnavailable as e:
        return False, str(e)


def device_arch(dev) -> str:
    drv = _drv()
    a = drv.CUdevice_attribute
    major = _ck(drv.cuDeviceGetAttribute(a.CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MAJOR, dev), "attr")
    minor = _ck(drv.cuDeviceGetAttribute(a.CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MINOR, dev), "attr")
    return f"sm_{major}{minor}"


class DeviceBuffer:
    def __init__(self, device: "CudaDevice", nbytes: int):
        self.device = device
        self.nbytes = int(nbytes)
        self.ptr = int(_ck(_drv().cuMemAlloc(max(self.nbytes, 16)), "cuMemAlloc"))

    def upload(self, arr: np.ndarray) -> "DeviceBuffer":
        a = np.ascontiguousarray(arr)
        assert a.nbytes <= self.nbytes
        _ck(_drv().cuMemcpyHtoD(self.ptr, a.ctypes.data, a.nbytes), "cuMemcpyHtoD")
        return self

    def download(self, dtype, shape) -> np.ndarray:
        out = np.empty(shape, dtype=dtype)
        _ck(_drv().cuMemcpyDtoH(out.ctypes.data, self.ptr, out.nbytes), "cuMemcpyDtoH")
        return out

    def free(self) -> None:
        if self.ptr:
            _drv().cuMemFree(self.ptr)
            self.ptr = 0


class CudaDevice:
    """One GPU's primary context, with the modules loaded for it."""

    def __init__(self, ordinal: int = 0):
        ok, reason = cuda_status()
        if not ok:
            raise CudaUnavailable(reason)
        drv = _drv()
        self.description = reason
        self.dev = _ck(drv.cuDeviceGet(ordinal), "cuDeviceGet")
        self.arch = device_arch(self.dev)
        self.ctx = _ck(drv.cuDevicePrimaryCtxRetain(self.dev), "cuDevicePrimaryCtxRetain")
        _ck(drv.cuCtxSetCurrent(self.ctx), "cuCtxSetCurrent")
        a = drv.CUdevice_attribute
        self.max_smem = _ck(drv.cuDeviceGetAttribute(a.CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN, self.dev), "attr")
        self.sm_count = _ck(drv.cuDeviceGetAttribute(a.CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT, self.dev), "attr")
        self._functions: dict[KernelVariant, tuple] = {}

    def make_current(self) -> None:
        """Bind this GPU's context to the calling thread: contexts are per thread, and the
        Blender preview renders on a worker thread."""
        _ck(_drv().cuCtxSetCurrent(self.ctx), "cuCtxSetCurrent")

    def function(self, v: KernelVariant):
        """(CUfunction, CompiledKernel) for a variant, compiled for this GPU and loaded once."""
        if v in self._functions:
            return self._functions[v]
        drv = _drv()
        ck = compile_variant(v, self.arch)
        smem = ck.dynamic_smem
        if smem > self.max_smem:
            raise NeuvolError(f"network {v.channels}x{v.hidden_layers} needs {smem} bytes of shared memory per "
                              f"block, this GPU offers {self.max_smem}")
        module = _ck(drv.cuModuleLoadData(ck.cubin), f"cuModuleLoadData({v.name})")
        fn = _ck(drv.cuModuleGetFunction(module, _ENTRY[v.kernel].encode()), "cuModuleGetFunction")
        if smem > 48 * 1024:
            _ck(drv.cuFuncSetAttribute(fn, drv.CUfunction_attribute.CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES,
                                       smem), "cuFuncSetAttribute")
        self._functions[v] = (fn, ck, module)
        return self._functions[v]

    def alloc(self, nbytes: int) -> DeviceBuffer:
        return DeviceBuffer(self, nbytes)

    def to_device(self, arr: np.ndarray) -> DeviceBuffer:
        a = np.ascontiguousarray(arr)
        return DeviceBuffer(self, a.nbytes).upload(a)

    def texture3d_rgba8(self, q: np.ndarray):
        """(array, texture object) for uint8 (Rz, Ry, Rx, 4): normalised float reads, linear
        filtering, clamp addressing, normalised coordinates (docs/model.md, latent grid)."""
        drv = _drv()
        q = np.ascontiguousarray(q, dtype=np.uint8)
        rz, ry, rx, _ = q.shape
        desc = drv.CUDA_ARRAY3D_DESCRIPTOR()
        desc.Width, desc.Height, desc.Depth = rx, ry, rz
        desc.Format = drv.CUarray_format.CU_AD_FORMAT_UNSIGNED_INT8
        desc.NumChannels = 4
        desc.Flags = 0
        arr = _ck(drv.cuArray3DCreate(desc), "cuArray3DCreate")
        cp = drv.CUDA_MEMCPY3D()
        cp.srcMemoryType = drv.CUmemorytype.CU_MEMORYTYPE_HOST
        cp.srcHost = q.ctypes.data
        cp.srcPitch = rx * 4
        cp.srcHeight = ry
        cp.dstMemoryType = drv.CUmemorytype.CU_MEMORYTYPE_ARRAY
        cp.dstArray = arr
        cp.WidthInBytes, cp.Height, cp.Depth = rx * 4, ry, rz
        _ck(drv.cuMemcpy3D(cp), "cuMemcpy3D")
        res = drv.CUDA_RESOURCE_DESC()
        res.resType = drv.CUresourcetype.CU_RESOURCE_TYPE_ARRAY
        res.res.array.hArray = arr
        tex = drv.CUDA_TEXTURE_DESC()
        clamp = drv.CUaddress_mode.CU_TR_ADDRESS_MODE_CLAMP
        tex.addressMode = [clamp, clamp, clamp]
        tex.filterMode = drv.CUfilter_mode.CU_TR_FILTER_MODE_LINEAR
        tex.flags = drv.CU_TRSF_NORMALIZED_COORDINATES
        obj = _ck(drv.cuTexObjectCreate(res, tex, None), "cuTexObjectCreate")
        return arr, obj

    def launch(self, v: KernelVariant, grid: tuple[int, int], params: ctypes.Structure) -> None:
        drv = _drv()
        fn, ck, _ = self.function(v)
        args = (ctypes.c_void_p * 1)(ctypes.addressof(params))
        _ck(drv.cuLaunchKernel(fn, grid[0], grid[1], 1, 32 * v.warps, 1, 1, ck.dynamic_smem, 0,
                               ctypes.addressof(args), 0), f"cuLaunchKernel({v.name})")

    def synchronize(self) -> None:
        _ck(_drv().cuCtxSynchronize(), "cuCtxSynchronize")

    def timed(self, fn, repeats: int = 10) -> float:
        """Median milliseconds of fn() (which launches work), measured with CUDA events."""
        drv = _drv()
        start = _ck(drv.cuEventCreate(0), "cuEventCreate")
        stop = _ck(drv.cuEventCreate(0), "cuEventCreate")
        times = []
        for _ in range(repeats):
            _ck(drv.cuEventRecord(start, 0), "cuEventRecord")
            fn()
            _ck(drv.cuEventRecord(stop, 0), "cuEventRecord")
            _ck(drv.cuEventSynchronize(stop), "cuEventSynchronize")
            times.append(_ck(drv.cuEventElapsedTime(start, stop), "cuEventElapsedTime"))
        drv.cuEventDestroy(start)
        drv.cuEventDestroy(stop)
        return float(np.median(times))


_DEVICES: dict[int, "CudaDevice"] = {}


def shared_device(ordinal: int = 0) -> "CudaDevice":
    """The process's one CudaDevice per GPU, so every renderer and sampler shares its loaded
    modules instead of loading (and, without a disk cache, compiling) them again."""
    if ordinal not in _DEVICES:
        _DEVICES[ordinal] = CudaDevice(ordinal)
    return _DEVICES[ordinal]


# --------------------------------------------------------------------------------------------
# An asset on the device


class CudaAsset:
    """An asset's latent grids as textures and its packed weights, resident on one device."""

    def __init__(self, device: CudaDevice, asset, fp32_accum: bool = True):
        self.device = device
        self.asset = asset
        self.fp32_accum = fp32_accum
        cfg = asset.config
        f = cfg.latent_features
        self.ntex = max(f // 4, 1)
        self.textures = []  # per keyframe: list of texture objects
        self._arrays = []
        for g in asset.grids:
            objs = []
            for t in range(f // 4):
                arr, obj = device.texture3d_rgba8(np.moveaxis(np.asarray(g.q[4 * t:4 * t + 4]), 0, -1))
                self._arrays.append(arr)
                objs.append(int(obj))
            self.textures.append(objs or [0])
        self._blob: DeviceBuffer | None = None
        self.affine = device.alloc(max(4 * f, 4) * 4)

    def close(self) -> None:
        """Release the textures, their arrays and the buffers now (GPU memory is not garbage
        collected with the Python objects)."""
        drv = _drv()
        self.device.make_current()
        for objs in self.textures:
            for obj in objs:
                if obj:
                    drv.cuTexObjectDestroy(obj)
        for arr in self._arrays:
            drv.cuArrayDestroy(arr)
        self.textures, self._arrays = [], []
        for b in (self._blob, self.affine):
            if b is not None:
                b.free()
        self._blob = None

    def variant(self, kernel: str, gradient: str = "none", render_mode: str = "dvr") -> KernelVariant:
        return variant_for(self.asset.config, kernel, gradient, render_mode, self.fp32_accum)

    def blob(self, v: KernelVariant) -> DeviceBuffer:
        if self._blob is None:
            self._blob = self.device.to_device(pack_blob(self.asset.weights, self.asset.biases, v))
        return self._blob

    def latent(self, v: KernelVariant, time: float | None):
        """The kernel's Latent struct for a time; uploads that time's affine decode."""
        a, b, wb, tn = time_weights(self.asset, time)
        lat = params_struct(v)._fields_[0][1]()
        for i, obj in enumerate(self.textures[a]):
            lat.tex[i] = obj
        for i, obj in enumerate(self.textures[b]):
            lat.tex[self.ntex + i] = obj
        lat.wkey, lat.time = wb, tn
        f = self.asset.config.latent_features
        if f:
            ga, gb = self.asset.grids[a], self.asset.grids[b]
            aff = np.concatenate([ga.lo, ga.hi - ga.lo, gb.lo, gb.hi - gb.lo]).astype(np.float32)
            self.affine.upload(aff)
        return lat


class CudaEvaluator:
    """Point sampling on the GPU: the counterpart of core/evaluator.Evaluator."""

    def __init__(self, asset, device: CudaDevice | None = None, fp32_accum: bool = True):
        self.device = device or shared_device()
        self.dasset = CudaAsset(self.device, asset, fp32_accum)
        self.asset = asset

    def close(self) -> None:
        self.dasset.close()

    def launch_sample(self, positions: DeviceBuffer, n: int, density: DeviceBuffer, gradient: DeviceBuffer | None = None,
                      method: str = "none", time: float | None = None) -> None:
        """Asynchronous launch on device buffers (for benchmarks: no transfers)."""
        v = self.dasset.variant("sample", method)
        p = params_struct(v)()
        p.lat = self.dasset.latent(v, time)
        p.blob, p.affine = self.dasset.blob(v).ptr, self.dasset.affine.ptr
        p.positions, p.density = positions.ptr, density.ptr
        p.gradient = gradient.ptr if gradient is not None else 0
        p.n = n
        p.res[:] = list(self.asset.config.latent_res)
        p.fd_h[:] = list((1.0 / np.asarray(self.asset.dims, np.float32)).astype(np.float32))
        per_block = 32 * v.warps
        blocks = min(-(-n // per_block), self.device.sm_count * 16)
        self.device.launch(v, (max(blocks, 1), 1), p)

    def _run(self, u: np.ndarray, method: str, time: float | None):
        self.device.make_current()
        u = np.ascontiguousarray(u, dtype=np.float32).reshape(-1, 3)
        n = u.shape[0]
        du = self.device.to_device(u)
        dv = self.device.alloc(4 * n)
        dg = self.device.alloc(12 * n) if method != "none" else None
        try:
            self.launch_sample(du, n, dv, dg, method, time)
            self.device.synchronize()
            v = dv.download(np.float32, (n,))
            g = dg.download(np.float32, (n, 3)) if dg is not None else None
        finally:
            for b in (du, dv, dg):
                if b is not None:
                    b.free()
        return v, g

    def sample(self, u: np.ndarray, time: float | None = None) -> np.ndarray:
        """Normalised density in [0, 1] at u (N, 3)."""
        return self._run(u, "none", time)[0]

    def sample_with_gradient(self, u: np.ndarray, time: float | None = None, method: str = "adjoint"):
        """(values, d value / d u): adjoint (unclamped network) or fd (clamped field, one voxel)."""
        if method not in ("fd", "adjoint"):
            raise NeuvolError(f"unknown gradient method {method!r}; choose fd or adjoint")
        return self._run(u, method, time)


class CudaRenderer:
    """The fused ray marcher for one asset (docs/rendering.md; core/render.render is the reference)."""

    def __init__(self, asset, device: CudaDevice | None = None, fp32_accum: bool = True):
        self.device = device or shared_device()
        self.dasset = CudaAsset(self.device, asset, fp32_accum)
        self.asset = asset
        self._frame: dict = {}
        self.last_ms = 0.0

    def close(self) -> None:
        self.device.make_current()
        for b in self._frame.values():
            b.free()
        self._frame.clear()
        self.dasset.close()

    def prepare(self, camera, tf, settings=None, box_to_world=None, time: float | None = None):
        """Upload everything one frame needs; returns a launch closure (reused for timing)."""
        from .evaluator import AssetField
        from .render import RenderSettings, _check_box, empty_bricks, skip_distances
        from .transfer import lookup

        self.device.make_current()
        settings = settings if settings is not None else RenderSettings()
        settings.validate()
        grad = settings.gradient_method if (settings.mode == "iso" or settings.shading) else "none"
        v = self.dasset.variant("render", grad, settings.mode)
        box = _check_box(np.eye(4) if box_to_world is None else box_to_world)
        inv_box = np.linalg.inv(box)
        field = AssetField(self.asset, time)
        texture = np.ascontiguousarray(tf.texture(), dtype=np.float32)
        slope = np.zeros_like(texture)
        slope[:-1] = texture[1:] - texture[:-1]
        skip = skip_distances(empty_bricks(field, tf, settings, texture))
        w, h = camera.width, camera.height
        bufs = self._frame
        for b in bufs.values():
            b.free()
        bufs.clear()
        bufs["tf"], bufs["slope"] = self.device.to_device(texture), self.device.to_device(slope)
        bufs["rgba"], bufs["depth"] = self.device.alloc(16 * w * h), self.device.alloc(4 * w * h)
        p = params_struct(v)()
        p.lat = self.dasset.latent(v, time)
        p.blob, p.affine = self.dasset.blob(v).ptr, self.dasset.affine.ptr
        p.tf, p.tf_slope = bufs["tf"].ptr, bufs["slope"].ptr
        if skip is not None:
            bufs["skip"] = self.device.to_device(np.ascontiguousarray(skip, dtype=np.int32))
            p.skip = bufs["skip"].ptr
            p.brick = field.bricks.brick
            p.bricks[:] = list(skip.shape[::-1])
        else:
            p.skip, p.brick = 0, 1
            p.bricks[:] = [1, 1, 1]
        p.rgba, p.depth = bufs["rgba"].ptr, bufs["depth"].ptr
        p.inv_pv[:] = list(np.linalg.inv(camera.projection_matrix @ camera.view_matrix).ravel())
        p.inv_box[:] = list(inv_box.ravel())
        p.box[:] = list(box.ravel())
        p.view_row[:] = list(camera.view_matrix[2])
        p.width, p.height, p.tf_res = w, h, texture.shape[0]
        p.res[:] = list(self.asset.config.latent_res)
        p.dims[:] = list(np.asarray(field.dims, np.float32))
        p.step = settings.step
        p.alpha_scale = np.float32(tf.opacity_scale * settings.opacity_scale)
        p.early_termination, p.depth_threshold = settings.early_termination, settings.depth_threshold
        p.iso, p.iso_steps = settings.iso_value, settings.iso_refine_steps
        p.shading = int(settings.shading)
        mat = settings.material
        p.ka, p.kd, p.ks, p.shininess = mat.ambient, mat.diffuse, mat.specular, mat.shininess
        p.iso_rgb[:] = list(lookup(texture, np.array([settings.iso_value], np.float32))[0, :3])
        p.inv_box3[:] = list(inv_box[:3, :3].astype(np.float32).ravel())
        grid = (-(-w // 8), -(-h // (4 * v.warps)))
        self._params = p  # kept alive for the launches
        return lambda: self.device.launch(v, grid, p)

    def render(self, camera, tf, settings=None, box_to_world=None, time: float | None = None):
        """RenderResult like core.render.render, with the same arguments and defaults."""
        from .render import RenderResult

        start = _time.perf_counter()
        launch = self.prepare(camera, tf, settings, box_to_world, time)
        self.last_ms = self.device.timed(launch, repeats=1)
        rgba = self._frame["rgba"].download(np.float32, (camera.height, camera.width, 4))
        depth = self._frame["depth"].download(np.float32, (camera.height, camera.width))
        return RenderResult(rgba, depth, 0, _time.perf_counter() - start, True)
