"""Viewport preview: ray-march the compressed asset from the current 3D view.

A POST_PIXEL draw handler shows, per region and neural object, the latest image a background
thread rendered for the current view. Rendering is progressive: when the view (or a Look setting)
changes, a coarse image (1/8 resolution) is rendered first; as long as nothing changes the next
pass halves the scale until the full resolution is reached. The renderer is the CPU reference
(numpy releases the GIL, so Blender stays responsive); the thread never touches bpy.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import bpy
import numpy as np

from .look import object_box, render_settings, transfer_function, view_camera
from .storage import has_asset, load_object_asset

SCALES = (8, 4, 2, 1)

_handle = None
_previews: dict[tuple[int, str], "Preview"] = {}
_generation = [0]  # bumped by invalidate(): Look settings changed


@dataclass
class Preview:
    """One region's progressive preview of one object."""

    key: tuple = ()
    level: int = 0
    rgba: np.ndarray | None = None
    texture: object = None
    texture_of: int = -1
    thread: threading.Thread | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    serial: int = 0

    def busy(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def request(self, key: tuple, make_job) -> None:
        """Start the next pass for `key` if one is due; a new key restarts from the coarse level."""
        if key != self.key:
            self.cancel.set()
            self.key, self.level = key, 0
        elif self.level >= len(SCALES) or self.busy():
            return
        if self.busy():
            return
        scale = SCALES[self.level]
        self.level += 1
        self.cancel = threading.Event()
        job = make_job(scale)
        self.thread = threading.Thread(target=self._run, args=(job, self.cancel), daemon=True)
        self.thread.start()

    def _run(self, job, cancel) -> None:
        try:
            rgba = job(lambda: not cancel.is_set())
        except Exception as e:  # noqa: BLE001 - on a worker thread nobody else would see it
            from .renderers import notice_once

            notice_once(f"viewport preview failed: {e}")
            self.level = len(SCALES)  # no more passes until the view or the object changes
            return
        if rgba is not None and not cancel.is_set():
            self.rgba = rgba
            self.serial += 1


def view_key(region, region_3d, obj) -> tuple:
    from .frames import OFFSET_KEY

    return (region.width, region.height, tuple(map(tuple, region_3d.view_matrix)),
            tuple(map(tuple, region_3d.window_matrix)), tuple(map(tuple, obj.matrix_world)), _generation[0],
            float(obj.get(OFFSET_KEY, 0.0)))


def make_render_job(obj, region, region_3d):
    """Everything bpy-side is read now; the returned job(scale) -> job(keep_going) runs anywhere."""
    from .frames import object_time
    from .renderers import asset_renderer

    asset = load_object_asset(obj)
    tf = transfer_function(obj)
    box = object_box(obj)
    settings = render_settings(obj, threads=1)
    cameras = {s: view_camera(region, region_3d, s) for s in SCALES}
    renderer = asset_renderer(asset, "preview")
    time = object_time(obj)

    def for_scale(scale):
        def job(keep_going):
            result = renderer.render(cameras[scale], tf, settings, box, time, progress=lambda _r, _f: keep_going())
            return result.rgba if result.complete else None
        return job

    return for_scale


def draw_rgba(rgba: np.ndarray, width: int, height: int, texture=None):
    """Draw a (h, w, 4) premultiplied image stretched over the region; returns the GPU texture."""
    import gpu
    from gpu_extras.presets import draw_texture_2d

    if texture is None:
        h, w = rgba.shape[:2]
        flat = np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel()
        texture = gpu.types.GPUTexture((w, h), format="RGBA32F", data=gpu.types.Buffer("FLOAT", flat.size, flat))
    gpu.state.blend_set("ALPHA_PREMULT")
    draw_texture_2d(texture, (0, 0), width, height)
    gpu.state.blend_set("NONE")
    return texture


def draw_callback() -> None:
    context = bpy.context
    region, region_3d = context.region, context.region_data
    if region is None or region_3d is None:
        return
    for obj in context.visible_objects:
        s = getattr(obj, "neuvol", None)
        if s is None or not s.is_neural or not s.show_overlay or not has_asset(obj):
            continue
        preview = _previews.setdefault((region.as_pointer(), obj.name), Preview())
        try:
            preview.request(view_key(region, region_3d, obj),
                            lambda scale: make_render_job(obj, region, region_3d)(scale))
        except Exception as err:  # a broken asset must not break viewport drawing
            s.show_overlay = False
            print(f"neuvol: viewport preview of {obj.name} stopped: {err}")
            continue
        if preview.rgba is None:
            continue
        if preview.texture_of != preview.serial:
            preview.texture, preview.texture_of = None, preview.serial
        preview.texture = draw_rgba(preview.rgba, region.width, region.height, preview.texture)


def _tick() -> float | None:
    """Timer: redraw viewports while a preview pass is running or has just finished."""
    if _handle is None:
        return None
    pending = any(p.busy() or p.texture_of != p.serial or p.level < len(SCALES) for p in _previews.values())
    if pending and bpy.context.window_manager is not None:
        for window in bpy.context.window_manager.windows:
            for area in window.screen.areas:
                if area.type == "VIEW_3D":
                    area.tag_redraw()
    return 0.2


def invalidate() -> None:
    """A Look setting changed: every preview restarts from the coarse pass."""
    _generation[0] += 1


def register_overlay() -> None:
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(draw_callback, (), "WINDOW", "POST_PIXEL")
        bpy.app.timers.register(_tick, first_interval=0.2, persistent=True)


def unregister_overlay() -> None:
    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    for preview in _previews.values():
        preview.cancel.set()
    _previews.clear()
