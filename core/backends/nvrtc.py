"""NVRTC compilation of the kernels in cuda/ and the on-disk cubin cache (needs no GPU).

Compiled images are cached under $NEUVOL_CACHE_DIR or $XDG_CACHE_HOME/neuvol/cuda (default
~/.cache/neuvol/cuda), keyed by the kernel sources, the options, the architecture and the NVRTC
version. The shared-memory layout and parameter-struct mirrors are checked against values the
kernel embeds in its PTX (`nv_layout`, `nv_params_size`) on every compilation, so a drift fails
loudly instead of corrupting a launch.
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import time as _time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BackendUnavailable, KernelCompileError, NeuvolError
from ..paths import CUDA_DIR
from ..util.atomic import atomic_write_bytes
from .cuda_abi import params_struct
from .cuda_variants import ENTRY, SOURCE, KernelVariant, SmemLayout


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
        from cuda.bindings import nvrtc  # cuda-python: optional (pip install 'neuvol[cuda]')
    except ImportError as e:
        raise BackendUnavailable(f"cuda-bindings is not installed ({e}); pip install 'neuvol[cuda]'") from None
    try:
        nvrtc.nvrtcVersion()
    except Exception as e:  # noqa: BLE001 - the loader raises several types
        raise BackendUnavailable(f"NVRTC cannot be loaded: {str(e).splitlines()[0]}") from None
    return nvrtc


def nvrtc_version() -> str:
    nv = _nvrtc()
    _, major, minor = nv.nvrtcVersion()
    return f"{major}.{minor}"


def cache_dir(kind: str = "cuda") -> Path:
    """Where compiled kernels are kept: $NEUVOL_CACHE_DIR, else the user's cache folder; `kind`
    is "cuda" (cubins) or "emulator" (host libraries)."""
    if os.environ.get("NEUVOL_CACHE_DIR"):
        base = Path(os.environ["NEUVOL_CACHE_DIR"])
        return base if kind == "cuda" else base / kind
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "neuvol" / kind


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
                         "entry": ENTRY[v.kernel]}).encode())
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
    src = sources[SOURCE[v.kernel]]
    err, prog = nv.nvrtcCreateProgram(src, SOURCE[v.kernel].encode(), 0, [], [])
    opts = [o.encode() for o in _options(v, arch, choice)]
    try:
        (res,) = nv.nvrtcCompileProgram(prog, len(opts), opts)
        _, n = nv.nvrtcGetProgramLogSize(prog)
        buf = b" " * n
        nv.nvrtcGetProgramLog(prog, buf)
        log = buf.rstrip(b"\0 ").decode(errors="replace")
        if res != nv.nvrtcResult.NVRTC_SUCCESS:
            raise KernelCompileError(f"NVRTC failed to compile {v.name} for {arch}", log)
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
