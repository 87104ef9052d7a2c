"""The emulated CUDA device: the same kernels as the GPU runs (cuda/*.cu, *.cuh), compiled as
host C++ with the emulator runtime (cuda_emulator/) and run on the CPU, behind the interface of
the real device (cuda_driver.py), so everything above it (core/backends/cuda_frontend.py: parameter packing,
weight blob, textures, launch geometry) is exercised unchanged.

It is slow (every CUDA thread is a fiber; the tensor-core products are computed lane by lane)
and exists to check the GPU path on any machine: `--device cuda-emulator` on `neuvol render`,
`decode` and `evaluate`; `auto` never picks it. What it checks and how: docs/cuda.md, "The
emulated device". Needs a C++17 compiler (g++ or clang++; $CXX), found at first use; each
variant is compiled once and cached like the cubins ($NEUVOL_CACHE_DIR/emulator).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import time as _time
from pathlib import Path

import numpy as np

from ..errors import BackendUnavailable, EmulatorFault, KernelCompileError
from ..paths import CUDA_DIR, EMULATOR_DIR
from ..util.atomic import atomic_write
from .cuda_abi import params_struct
from .cuda_variants import ENTRY, SMEM_BUDGET, SOURCE, KernelVariant, SmemLayout
from .nvrtc import cache_dir

PARAMS = {"sample": "SampleParams", "render": "RenderParams"}
FLAGS = (
    "-std=c++17", "-O2", "-g", "-fPIC", "-shared",
    "-ffp-contract=off",       # the kernels' explicit _rn operations must not become FMAs
    "-fno-strict-aliasing",    # the kernels read halves as u32 pairs, as CUDA allows
    "-fsanitize=alignment,bounds", "-fsanitize-undefined-trap-on-error",  # misaligned or out-of-bounds: a trap
    "-U_FORTIFY_SOURCE", "-D_FORTIFY_SOURCE=0",  # longjmp between fiber stacks
    "-Wno-unknown-pragmas", "-Wno-attributes",
)
DESCRIPTION = "emulated CUDA device (the CUDA kernels as C++ on the CPU)"


def compiler() -> str:
    """The C++ compiler: $CXX, else g++, else clang++."""
    for candidate in (os.environ.get("CXX"), "g++", "clang++", "c++"):
        if candidate and shutil.which(candidate):
            return shutil.which(candidate)
    raise BackendUnavailable("the CUDA emulator needs a C++17 compiler (g++ or clang++; set $CXX)")


def emulator_status() -> tuple[bool, str]:
    """(usable, description or reason) without raising."""
    try:
        compiler()
    except BackendUnavailable as e:
        return False, str(e)
    return True, DESCRIPTION


def launcher(entry: str, params: str, source: str) -> str:
    """A translation unit that runs kernel `entry` of `source` (taking one `params` struct by
    value, as every kernel here does) through the runtime: what `build` compiles."""
    return (f'#include "nvemu.hpp"\n#include "nvemu_runtime.cpp"\n#include "{source}"\n'
            f'extern "C" int nvemu_launch(const void* params, unsigned gx, unsigned gy, unsigned gz, unsigned bx,\n'
            f'                            unsigned by, unsigned bz, size_t smem, unsigned long long seed, char* err,\n'
            f'                            size_t err_len) {{\n'
            f'  const {params}* p = (const {params}*)params;\n'
            f'  return nvemu::launch("{entry}", [p] {{ {entry}(*p); }}, dim3{{gx, gy, gz}}, dim3{{bx, by, bz}}, smem,\n'
            f'                       seed, err, err_len);\n}}\n')


def build(unit: str, include: list[Path], defines: dict[str, int], name: str) -> Path:
    """The shared library of a translation unit (compiled on first use, then cached by the sources
    it can include, the flags and the compiler)."""
    cxx = compiler()
    flags = [f"-D{k}={val}" for k, val in defines.items()]
    h = hashlib.sha256(unit.encode())
    for folder in (*map(Path, include), EMULATOR_DIR):
        for p in sorted(folder.glob("*")):
            if p.is_file():
                h.update(p.name.encode() + b"\0" + p.read_bytes())
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    h.update(repr((FLAGS, flags, version)).encode())
    folder = cache_dir("emulator")
    target = folder / f"{name}-{h.hexdigest()[:16]}.so"
    if target.exists():
        return target
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="neuvol-emu-") as tmp:
        src = Path(tmp) / f"{name}.cpp"
        src.write_text(unit)

        def compile_into(out: Path) -> None:
            done = subprocess.run([cxx, *FLAGS, *flags, *(f"-I{d}" for d in include), f"-I{EMULATOR_DIR}", str(src),
                                   "-o", str(out)], capture_output=True, text=True)
            if done.returncode != 0:
                raise KernelCompileError(f"the C++ compiler rejected {name} for the emulated device", done.stderr)

        atomic_write(target, compile_into)  # never a half-written library in the cache
    return target


def compile_emulated(v: KernelVariant, sources: Path = CUDA_DIR) -> Path:
    """The shared library of one variant; `sources` is the kernel folder (tests point it at
    deliberately broken copies)."""
    return build(launcher(ENTRY[v.kernel], PARAMS[v.kernel], SOURCE[v.kernel]), [sources], v.defines(), v.name)


class Library:
    """A loaded emulator library: `launch` runs its kernel, a fault is an EmulatorFault naming the
    kernel, the thread and the source line."""

    def __init__(self, path: Path):
        self.path = path
        self.dll = ctypes.CDLL(str(path))
        self.dll.nvemu_launch.restype = ctypes.c_int
        self.dll.nvemu_launch.argtypes = [ctypes.c_void_p, *[ctypes.c_uint] * 6, ctypes.c_size_t, ctypes.c_ulonglong,
                                          ctypes.c_char_p, ctypes.c_size_t]

    def launch(self, params: ctypes.Structure, grid: tuple[int, ...], block: int, smem: int, seed: int = 0) -> None:
        gx, gy, gz = (*grid, 1, 1)[:3]
        err = ctypes.create_string_buffer(4096)
        rc = self.dll.nvemu_launch(ctypes.addressof(params), gx, gy, gz, block, 1, 1, smem, seed, err, len(err))
        if rc != 0:
            raise EmulatorFault(_with_source_lines(err.value.decode(errors="replace"), self.path))


class HostBuffer:
    """Device memory of the emulated device: host memory, 64-byte aligned like cudaMalloc's."""

    def __init__(self, nbytes: int):
        self.nbytes = int(nbytes)
        self._raw = np.zeros(max(self.nbytes, 16) + 64, dtype=np.uint8)
        start = (-self._raw.ctypes.data) % 64
        self.array = self._raw[start:start + max(self.nbytes, 16)]
        self.ptr = self.array.ctypes.data

    def upload(self, arr: np.ndarray) -> "HostBuffer":
        a = np.ascontiguousarray(arr)
        assert a.nbytes <= self.nbytes
        self.array[:a.nbytes] = a.view(np.uint8).ravel()
        return self

    def download(self, dtype, shape) -> np.ndarray:
        n = int(np.prod(shape)) * np.dtype(dtype).itemsize
        return self.array[:n].view(dtype).reshape(shape).copy()

    def free(self) -> None:
        self.ptr = 0


class _TextureStruct(ctypes.Structure):
    _fields_ = [("width", ctypes.c_int), ("height", ctypes.c_int), ("depth", ctypes.c_int),
                ("texels", ctypes.c_void_p)]


class HostTexture:
    """A uchar4 3D texture of the emulated device: `handle` is the address of its description
    (what the kernels' Latent holds, as they hold a CUtexObject on the GPU)."""

    def __init__(self, q: np.ndarray):
        self.texels = np.ascontiguousarray(q, dtype=np.uint8)
        rz, ry, rx, _ = self.texels.shape
        self._desc = _TextureStruct(rx, ry, rz, self.texels.ctypes.data)
        self.handle = ctypes.addressof(self._desc)

    def free(self) -> None:
        self.handle = 0


class EmulatedDevice:
    """The emulated device (same interface as driver.CudaDevice)."""

    name = "cuda-emulator"
    arch = "emulated"
    description = DESCRIPTION
    max_smem = SMEM_BUDGET  # what cuda-check proves on the real architectures: the same warps per block
    sm_count = 1            # point sampling then runs 16 blocks that stride through the samples

    def __init__(self, sources: Path = CUDA_DIR, seed: int | None = None):
        ok, why = emulator_status()
        if not ok:
            raise BackendUnavailable(why)
        self.sources = Path(sources)
        self.seed = int(os.environ.get("NEUVOL_EMULATOR_SEED", "0")) if seed is None else int(seed)
        self._libraries: dict[KernelVariant, Library] = {}

    def make_current(self) -> None:
        pass

    def library(self, v: KernelVariant) -> Library:
        """The variant's compiled library, loaded once, its layout mirrors checked."""
        if v not in self._libraries:
            lib = Library(compile_emulated(v, self.sources))
            _check_mirrors(v, lib.dll)
            self._libraries[v] = lib
        return self._libraries[v]

    def alloc(self, nbytes: int) -> HostBuffer:
        return HostBuffer(nbytes)

    def to_device(self, arr: np.ndarray) -> HostBuffer:
        a = np.ascontiguousarray(arr)
        return HostBuffer(a.nbytes).upload(a)

    def texture3d_rgba8(self, q: np.ndarray) -> HostTexture:
        return HostTexture(q)

    def launch(self, v: KernelVariant, grid: tuple[int, int], params: ctypes.Structure) -> None:
        self.library(v).launch(params, grid, 32 * v.warps, SmemLayout.of(v).dynamic_bytes, self.seed)

    def synchronize(self) -> None:
        pass

    def timed(self, fn, repeats: int = 10) -> float:
        """Median wall-clock milliseconds of fn() (the CPU's time, not a GPU's)."""
        times = []
        for _ in range(repeats):
            start = _time.perf_counter()
            fn()
            times.append((_time.perf_counter() - start) * 1e3)
        return float(np.median(times))


def _check_mirrors(v: KernelVariant, lib: ctypes.CDLL) -> None:
    """The same layout checks as for an NVRTC image, against the symbols of the host build."""
    lay = SmemLayout.of(v)
    got = list((ctypes.c_uint64 * 4).in_dll(lib, "nv_layout"))
    want = [lay.blob_bytes, lay.off_affine, lay.warp_bytes, lay.network_bytes]
    if got != want:
        raise RuntimeError(f"{v.name}: shared-memory layout mirror {want} != kernel {got}")
    size = ctypes.c_uint64.in_dll(lib, "nv_params_size").value
    if size != ctypes.sizeof(params_struct(v)):
        raise RuntimeError(f"{v.name}: parameter struct mirror is {ctypes.sizeof(params_struct(v))} bytes, "
                           f"the kernel's {size}")


def _with_source_lines(message: str, library: Path) -> str:
    """'... at pc+0x1234' becomes '... at cuda/render.cu:210 (fvsrn_render)' (addr2line, from -g)."""
    m = re.search(r"pc\+0x([0-9a-f]+)", message)
    tool = shutil.which("addr2line")
    if m is None or tool is None:
        return message
    done = subprocess.run([tool, "-e", str(library), "-f", "-C", "-i", f"0x{m.group(1)}"],
                          capture_output=True, text=True)
    lines = [line.strip() for line in done.stdout.splitlines() if line.strip()]
    if len(lines) < 2 or lines[1].startswith("??"):
        return message
    where = " in ".join(f"{Path(loc.split(' ')[0]).name} ({fn.split('(')[0]})"
                        for fn, loc in zip(lines[0::2], lines[1::2]))
    return message.replace(m.group(0), where)


_SHARED: list[EmulatedDevice] = []


def shared_device() -> EmulatedDevice:
    """The process's one emulated device (its compiled libraries are loaded once)."""
    if not _SHARED:
        _SHARED.append(EmulatedDevice())
    return _SHARED[0]
