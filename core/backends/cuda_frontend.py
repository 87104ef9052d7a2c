"""An asset on a CUDA device, and the two things it does there: point sampling and the fused ray
marcher. The device is the real GPU (cuda_driver.py) or the emulated one (cuda_emulator.py): both offer
`make_current`, `alloc`, `to_device`, `texture3d_rgba8`, `launch`, `synchronize`, `timed`,
`max_smem` and `sm_count`, so what is built and launched here is the same for both.
"""
from __future__ import annotations

import time as _time

import numpy as np

from ..errors import NeuvolError
from ..render.cpu_renderer import RenderResult, RenderSettings
from ..render.frame_setup import check_box, empty_bricks, skip_distances
from ..render.transfer import lookup
from .cuda_abi import params_struct
from .cuda_variants import KernelVariant, pack_blob, variant_for


class GpuAsset:
    """An asset's latent grids as textures and its packed weights, resident on one device."""

    def __init__(self, device, asset, fp32_accum: bool = True):
        self.device = device
        self.asset = asset
        self.fp32_accum = fp32_accum
        device.make_current()  # allocations belong to the calling thread's context
        cfg = asset.config
        f = cfg.latent_features
        self.ntex = max(f // 4, 1)
        self._textures = []
        self.handles = []  # per keyframe: texture objects
        for g in asset.grids:
            handles = []
            for t in range(f // 4):
                tex = device.texture3d_rgba8(np.moveaxis(np.asarray(g.q[4 * t:4 * t + 4]), 0, -1))
                self._textures.append(tex)
                handles.append(tex.handle)
            self.handles.append(handles or [0])
        self._blob = None
        self.affine = device.alloc(max(4 * f, 4) * 4)

    def close(self) -> None:
        """Release the textures and buffers now (device memory is not garbage collected with the
        Python objects)."""
        self.device.make_current()
        for tex in self._textures:
            tex.free()
        self._textures, self.handles = [], []
        for b in (self._blob, self.affine):
            if b is not None:
                b.free()
        self._blob = None

    def variant(self, kernel: str, gradient: str = "none", render_mode: str = "dvr") -> KernelVariant:
        return variant_for(self.asset.config, kernel, gradient, render_mode, self.fp32_accum, self.device.max_smem)

    def blob(self, v: KernelVariant):
        if self._blob is None:
            self._blob = self.device.to_device(pack_blob(self.asset.weights, self.asset.biases, v))
        return self._blob

    def latent(self, v: KernelVariant, time: float | None):
        """The kernel's Latent struct for a time; uploads that time's affine decode."""
        a, b, wb, tn = self.asset.time_weights(time)
        lat = params_struct(v)._fields_[0][1]()
        for i, h in enumerate(self.handles[a]):
            lat.tex[i] = h
        for i, h in enumerate(self.handles[b]):
            lat.tex[self.ntex + i] = h
        lat.wkey, lat.time = wb, tn
        if self.asset.config.latent_features:
            ga, gb = self.asset.grids[a], self.asset.grids[b]
            self.affine.upload(np.concatenate([ga.lo, ga.hi - ga.lo, gb.lo, gb.hi - gb.lo]).astype(np.float32))
        return lat


class GpuEvaluator:
    """Point sampling on the device: the counterpart of core/evaluation/evaluator.Evaluator."""

    def __init__(self, asset, device, fp32_accum: bool = True):
        self.device = device
        self.dasset = GpuAsset(device, asset, fp32_accum)
        self.asset = asset

    def close(self) -> None:
        self.dasset.close()

    def launch_sample(self, positions, n: int, density, gradient=None, method: str = "none",
                      time: float | None = None) -> None:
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


class GpuRenderer:
    """The fused ray marcher for one asset (docs/rendering.md; core/render/cpu_renderer.render is the reference)."""

    def __init__(self, asset, device, fp32_accum: bool = True):
        self.device = device
        self.dasset = GpuAsset(device, asset, fp32_accum)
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
        self.device.make_current()
        settings = settings if settings is not None else RenderSettings()
        settings.validate()
        grad = settings.gradient_method if (settings.mode == "iso" or settings.shading) else "none"
        v = self.dasset.variant("render", grad, settings.mode)
        box = check_box(np.eye(4) if box_to_world is None else box_to_world)
        inv_box = np.linalg.inv(box)
        texture = np.ascontiguousarray(tf.texture(), dtype=np.float32)
        slope = np.zeros_like(texture)
        slope[:-1] = texture[1:] - texture[:-1]
        bricks = self.asset.bricks
        skip = skip_distances(empty_bricks(bricks, tf, settings, texture))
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
            p.brick = bricks.brick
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
        p.dims[:] = list(np.asarray(self.asset.dims, np.float32))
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
        """RenderResult like core.render.cpu_renderer.render, with the same arguments and defaults."""
        start = _time.perf_counter()
        launch = self.prepare(camera, tf, settings, box_to_world, time)
        self.last_ms = self.device.timed(launch, repeats=1)
        rgba = self._frame["rgba"].download(np.float32, (camera.height, camera.width, 4))
        depth = self._frame["depth"].download(np.float32, (camera.height, camera.width))
        return RenderResult(rgba, depth, 0, _time.perf_counter() - start, True)
