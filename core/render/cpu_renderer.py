"""Render a Field to premultiplied RGBA + depth: the reference renderer (docs/rendering.md).

Frames are cut into tiles that threads take in turn (numpy releases the GIL inside its array
loops); each tile is one wavefront (core/render/wavefront.py). An optional low-resolution pass goes to the
progress callback first so a viewport shows something at once.
"""
from __future__ import annotations

import math
import os
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Callable

import numpy as np

from ..errors import NeuvolError
from ..util.choices import Choice, values
from .camera import Camera
from .field import Field, check_gradient_method
from .frame_setup import check_box, empty_bricks, skip_distances
from .shading import Material
from .transfer import TransferFunction
from .wavefront import MarchSetup, Rays, march_tile

MODES = (
    Choice("dvr", "DVR", "Direct volume rendering through the transfer function"),
    Choice("iso", "Iso", "The first surface at the iso value, shaded"),
)
"""What a frame shows; their order is the kernels' NV_MODE (cuda/render.cu, glsl/march.frag)."""


@dataclass
class RenderSettings:
    """How to march (defaults are the spec's). threads 0 means one per CPU core; preview_scale
    <= 1 disables the low-resolution pass."""

    mode: str = "dvr"
    step: float = 0.5
    opacity_scale: float = 1.0
    early_termination: float = 0.99
    depth_threshold: float = 0.1
    iso_value: float = 0.5
    iso_refine_steps: int = 8
    shading: bool = False
    gradient_method: str = "fd"
    empty_space_skipping: bool = True
    tile_size: int = 64
    batch_steps: int = 16  # 512^2 bonsai asset: 3.1 s at 8, 2.8 s at 16 (fewer numpy calls per sample)
    threads: int = 0
    preview_scale: int = 0
    material: Material = dc_field(default_factory=Material)

    def validate(self) -> None:
        if self.mode not in values(MODES):
            raise NeuvolError(f"unknown render mode {self.mode!r}; choose one of {', '.join(values(MODES))}")
        if not (self.step > 0 and math.isfinite(self.step)):
            raise NeuvolError(f"step must be a positive number of voxels, got {self.step}")
        if not 0 < self.early_termination <= 1:
            raise NeuvolError(f"early termination opacity must be in (0, 1], got {self.early_termination}")
        if not 0 < self.depth_threshold <= 1:
            raise NeuvolError(f"depth threshold must be in (0, 1], got {self.depth_threshold}")
        if not (self.opacity_scale >= 0 and math.isfinite(self.opacity_scale)):
            raise NeuvolError(f"opacity scale must be a finite number >= 0, got {self.opacity_scale}")
        check_gradient_method(self.gradient_method)
        if self.tile_size < 1 or self.batch_steps < 1 or self.threads < 0 or self.iso_refine_steps < 0:
            raise NeuvolError("tile size and batch steps must be >= 1, threads and refine steps >= 0")


@dataclass
class RenderResult:
    rgba: np.ndarray       # float32 (H, W, 4), premultiplied linear
    depth: np.ndarray      # float32 (H, W), view depth, inf where nothing was hit
    samples: int = 0       # field samples taken (gradient stencils not counted)
    seconds: float = 0.0
    complete: bool = True  # False when the progress callback cancelled the render


Progress = Callable[[RenderResult, float], "bool | None"]


def _tile_rays(camera: Camera, x0: int, y0: int, w: int, h: int, inv_box: np.ndarray,
               dims: np.ndarray, step: float) -> Rays:
    rows, cols = np.mgrid[y0:y0 + h, x0:x0 + w]
    o, d, t_max = camera.rays(cols.ravel(), rows.ravel())
    ou = o @ inv_box[:3, :3].T + inv_box[:3, 3]
    du = d @ inv_box[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (0.0 - ou) / du
        tb = (1.0 - ou) / du
    inside = (ou >= 0) & (ou <= 1)
    lo = np.where(du == 0, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
    hi = np.where(du == 0, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
    t0 = np.maximum(lo.max(axis=1), 0.0)
    t1 = np.minimum(hi.min(axis=1), t_max)
    hit = np.nonzero(t0 < t1)[0]
    speed = np.linalg.norm(du[hit] * dims, axis=1)  # index-space length per unit t
    f32 = np.float32
    with np.errstate(divide="ignore"):
        inv = 1.0 / du[hit].astype(f32)
    return Rays(ou[hit].astype(f32), du[hit].astype(f32), inv, d[hit].astype(f32), t0[hit].astype(f32),
                t1[hit].astype(f32), (step / speed).astype(f32), hit)


def _tiles(width: int, height: int, size: int) -> list[tuple[int, int, int, int]]:
    return [(x, y, min(size, width - x), min(size, height - y))
            for y in range(0, height, size) for x in range(0, width, size)]


def _render_pass(setup: MarchSetup, camera: Camera, inv_box: np.ndarray, settings: RenderSettings,
                 threads: int, on_tile: Callable[[np.ndarray, np.ndarray, float], bool] | None = None):
    w, h = camera.width, camera.height
    rgba = np.zeros((h, w, 4), dtype=np.float32)
    depth = np.full((h, w), np.inf, dtype=np.float32)
    dims = np.asarray(setup.field.dims, dtype=np.float64)
    tiles = _tiles(w, h, settings.tile_size)

    def run(tile):
        x0, y0, tw, th = tile
        rays = _tile_rays(camera, x0, y0, tw, th, inv_box, dims, settings.step)
        return tile, march_tile(setup, rays, tw * th)

    samples = 0
    cancelled = False
    with ThreadPoolExecutor(max_workers=threads) as pool:
        pending = {pool.submit(run, t) for t in tiles}
        finished = 0
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                (x0, y0, tw, th), (trgba, tdepth, n) = fut.result()
                rgba[y0:y0 + th, x0:x0 + tw] = trgba.reshape(th, tw, 4)
                depth[y0:y0 + th, x0:x0 + tw] = tdepth.reshape(th, tw)
                samples += n
                finished += 1
            if on_tile is not None and not cancelled and on_tile(rgba, depth, finished / len(tiles)) is False:
                cancelled = True
                for fut in pending:
                    fut.cancel()
                pending = {f for f in pending if not f.cancelled()}
    return rgba, depth, samples, not cancelled


def render(field: Field, camera: Camera, tf: TransferFunction, settings: RenderSettings | None = None,
           box_to_world: np.ndarray = np.eye(4), progress: Progress | None = None) -> RenderResult:
    """Render `field`, whose normalised box sits at `box_to_world` (normalised [0,1]^3 -> world,
    e.g. object_matrix @ volume.normalised_to_world()), as seen by `camera`.

    progress(result, fraction) is called with the nearest-upscaled preview (fraction 0) and after
    every finished tile of the full image; returning False stops the render, whose result then
    has complete=False.
    """
    start = time.perf_counter()
    settings = settings if settings is not None else RenderSettings()
    settings.validate()
    m = check_box(box_to_world)
    inv_box = np.linalg.inv(m)
    texture = tf.texture()
    skip = skip_distances(empty_bricks(getattr(field, "bricks", None), tf, settings, texture))
    counts = np.array(skip.shape[::-1] if skip is not None else (1, 1, 1), dtype=np.intp)
    slope = np.zeros_like(texture)
    slope[:-1] = texture[1:] - texture[:-1]
    setup = MarchSetup(
        field=field, texture=texture, tex_alpha=np.ascontiguousarray(texture[:, 3]),
        tex_alpha_slope=np.ascontiguousarray(slope[:, 3]), tex_rgb=np.ascontiguousarray(texture[:, :3]),
        tex_rgb_slope=np.ascontiguousarray(slope[:, :3]), alpha_scale=tf.opacity_scale * settings.opacity_scale,
        step=float(settings.step), mode=settings.mode, early_termination=float(settings.early_termination),
        depth_threshold=float(settings.depth_threshold), iso_value=float(settings.iso_value),
        iso_refine_steps=int(settings.iso_refine_steps), shading=settings.shading,
        gradient_method=settings.gradient_method, batch_steps=int(settings.batch_steps),
        skip=None if skip is None else skip.ravel(), brick_counts=counts,
        brick_strides=np.array([1, counts[0], counts[0] * counts[1]], dtype=np.intp),
        brick=field.bricks.brick if skip is not None else 1,
        inv_box3=inv_box[:3, :3], box_to_world=m, view_row=camera.view_matrix[2].copy(),
        material=settings.material)
    threads = settings.threads or os.cpu_count() or 1
    total = 0
    w, h = camera.width, camera.height
    if progress is not None and settings.preview_scale > 1:
        s = settings.preview_scale
        small = camera.resized(max(1, -(-w // s)), max(1, -(-h // s)))
        p_rgba, p_depth, n, _ = _render_pass(setup, small, inv_box, settings, threads)
        total += n
        rows = np.minimum(np.arange(h) * small.height // h, small.height - 1)
        cols = np.minimum(np.arange(w) * small.width // w, small.width - 1)
        preview = RenderResult(p_rgba[rows][:, cols], p_depth[rows][:, cols], n, time.perf_counter() - start, False)
        if progress(preview, 0.0) is False:
            return preview

    def on_tile(rgba, depth, fraction):
        if progress is None:
            return True
        return progress(RenderResult(rgba.copy(), depth.copy(), 0, time.perf_counter() - start, fraction >= 1.0), fraction)

    rgba, depth, n, complete = _render_pass(setup, camera, inv_box, settings, threads, on_tile)
    total += n
    return RenderResult(rgba, depth, total, time.perf_counter() - start, complete)
