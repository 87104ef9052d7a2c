"""The real CUDA device through the driver API (cuda-python's `cuda.bindings`, no nvcc, no CUDA
headers): context, memory, latent textures and launches of the NVRTC-compiled kernels.

`core/backends/cuda_emulator.py` offers the same interface on the CPU; everything above it
(`core/backends/cuda_frontend.py`) is shared.
"""
from __future__ import annotations

import ctypes

import numpy as np

from ..errors import BackendUnavailable, DriverError
from .cuda_variants import ENTRY, KernelVariant
from .nvrtc import _nvrtc, compile_variant


def _drv():
    try:
        from cuda.bindings import driver  # cuda-python: optional (pip install 'neuvol[cuda]')
    except ImportError as e:
        raise BackendUnavailable(f"cuda-bindings is not installed ({e}); pip install 'neuvol[cuda]'") from None
    return driver


def _ck(result, what: str):
    drv = _drv()
    err, rest = result[0], result[1:]
    if err != drv.CUresult.CUDA_SUCCESS:
        _, msg = drv.cuGetErrorString(err)
        raise DriverError(what, err.name, msg.decode() if isinstance(msg, bytes) else str(msg))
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
    except BackendUnavailable as e:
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


class Texture:
    """A texture object (`handle`, what a kernel's Latent holds) and the array behind it."""

    def __init__(self, handle: int, array):
        self.handle, self._array = handle, array

    def free(self) -> None:
        if self.handle:
            drv = _drv()
            drv.cuTexObjectDestroy(self.handle)
            drv.cuArrayDestroy(self._array)
            self.handle = 0


class CudaDevice:
    """One GPU's primary context, with the modules loaded for it."""

    def __init__(self, ordinal: int = 0):
        ok, reason = cuda_status()
        if not ok:
            raise BackendUnavailable(reason)
        drv = _drv()
        self.description = reason
        self.name = "cuda"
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
        module = _ck(drv.cuModuleLoadData(ck.cubin), f"cuModuleLoadData({v.name})")
        fn = _ck(drv.cuModuleGetFunction(module, ENTRY[v.kernel].encode()), "cuModuleGetFunction")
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

    def texture3d_rgba8(self, q: np.ndarray) -> "Texture":
        """A texture of uint8 (Rz, Ry, Rx, 4): normalised float reads, linear filtering, clamp
        addressing, normalised coordinates (docs/model.md, latent grid)."""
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
        return Texture(int(obj), arr)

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
