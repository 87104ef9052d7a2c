"""Viewport preview: ray-march the compressed asset from the current 3D view.

A POST_VIEW draw handler shows, per region and neural object, an image of the object from the
current view, depth-tested against the scene (`glsl/preview.*`: each pixel at the depth the
renderer reports, so meshes in front hide it). Everything it depends on (`view_key`: the view,
the object's placement and Look settings, its colour ramp, the asset's content, the frame)
restarts it coarse. Two ways to get the image, by the Render Device preference:

- On Blender's GPU module (the "gpu" backend, glsl/): marched in the draw handler itself into
  GPU textures and drawn from there, no read-back: at 1/MOVING_SCALE resolution while the view
  keeps changing, at full resolution once it has rested SETTLE_S.
- Elsewhere (CPU, CUDA): a background thread renders (numpy releases the GIL, so Blender stays
  responsive; the thread never touches bpy), progressively: a 1/8 resolution image first, then
  halving the scale while nothing changes, until the full resolution.

While an object trains, the preview shows the training's latest snapshot (`preview_asset`),
so the volume sharpens as the network learns. The timer that redraws while passes are due stops
when none is, and previews no longer drawn (hidden objects, closed views) are dropped.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import gpu
import numpy as np
from gpu_extras.batch import batch_for_shader

from ...core.asset.format import load_asset_bytes
from ...core.paths import GLSL_DIR
from ...core.train.snapshots import snapshot_path
from ..jobs import job_of
from ..reporting import notice_once, redraw
from ..scene.objects import is_neural
from ..scene.placement import box_to_world
from ..scene.scene_time import OFFSET_KEY, object_time
from ..scene.storage import asset_version, has_asset, load_object_asset
from . import display
from .inputs import composite_settings, transfer_function, view_camera
from .renderer_cache import asset_renderer
from .selection import Placement, placements

SCALES = (8, 4, 2, 1)
MOVING_SCALE = 2  # the GPU preview's scale while the view changes
SETTLE_S = 0.25   # then full resolution once the view has rested this long
FORGET_AFTER_S = 2.0  # a preview not drawn for this long is dropped

_handle = None
_previews: dict[tuple[int, int], "Preview"] = {}
_generation = [0]  # bumped by invalidate(): Look settings changed


_snapshots: dict[int, tuple[tuple, object]] = {}  # object session_uid -> (preview_version, Asset)


def training_snapshot(obj) -> Path | None:
    """The snapshot file (core/train/snapshots.py) of `obj`'s training in progress, when it has one."""
    job = job_of(obj, "Training")
    snap = snapshot_path(Path(job.work.output)) if job is not None and job.work.output else None
    return snap if snap is not None and snap.is_file() else None


def has_preview(obj) -> bool:
    """Whether the viewport has something of `obj` to show: its asset or a training snapshot."""
    return has_asset(obj) or training_snapshot(obj) is not None


def preview_version(obj) -> tuple:
    """asset_version of what the viewport shows (preview_asset)."""
    snap = training_snapshot(obj)
    if snap is not None:
        try:
            stat = snap.stat()
            return ("snapshot", str(snap), stat.st_mtime_ns, stat.st_size)
        except FileNotFoundError:  # training just finished and removed it
            pass
    return asset_version(obj)


def preview_asset(obj):
    """What the viewport shows of `obj`: the training's latest snapshot while it trains (the
    volume sharpens as the network learns), else the asset."""
    key = preview_version(obj)
    if key[0] != "snapshot":
        return load_object_asset(obj)
    cached = _snapshots.get(obj.session_uid)
    if cached is not None and cached[0] == key:
        return cached[1]
    try:
        asset = load_asset_bytes(Path(key[1]).read_bytes(), name=key[1])
    except FileNotFoundError:
        return load_object_asset(obj)
    _snapshots.clear()  # one training's snapshot per object is plenty; a finished one is garbage
    _snapshots[obj.session_uid] = (key, asset)
    return asset



@dataclass
class Preview:
    """One region's progressive preview of one object."""

    key: tuple = ()
    level: int = 0
    rgba: np.ndarray | None = None
    depth: np.ndarray | None = None
    textures: tuple = ()
    texture_of: int = -1
    drawn_at: float = 0.0
    thread: threading.Thread | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    serial: int = 0
    changed_at: float = 0.0  # GPU path: when the key last changed
    marched: object = None   # GPU path: the latest frame's textures (gpu_render.Marched)
    marched_scale: int = 0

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
            result = job(lambda: not cancel.is_set())
        except Exception as e:  # noqa: BLE001 - on a worker thread nobody else would see it
            notice_once(f"viewport preview failed: {e}")
            self.level = len(SCALES)  # no more passes until the view or the object changes
            return
        if result is not None and not cancel.is_set():
            self.rgba, self.depth = result
            self.serial += 1

    def pending(self) -> bool:
        if self.marched is not None:
            return self.marched_scale != 1
        return self.busy() or self.texture_of != self.serial or self.level < len(SCALES)

    def march(self, key: tuple, renderer, region, region_3d, placement: Placement, now: float) -> bool:
        """GPU path: march the view (into textures) when the key changed or it has settled; False
        when the renderer cannot march (not the GPU module, or it just fell back)."""
        if key != self.key:
            self.cancel.set()
            self.key, self.changed_at, self.marched_scale = key, now, 0
        scale = 1 if now - self.changed_at >= SETTLE_S else MOVING_SCALE
        if self.marched is not None and self.marched_scale == scale:
            return True
        obj = placement.obj
        marched = renderer.march(view_camera(region, region_3d, scale), transfer_function(obj), composite_settings(obj),
                                 box_to_world(placement.matrix_world), object_time(obj, asset=renderer.asset),
                                 slot=id(self))
        if marched is None:
            self.marched, self.marched_scale = None, 0
            return False
        self.marched, self.marched_scale = marched, scale
        return True


def _ramp_key(obj) -> tuple:
    texture = obj.neuvol.transfer_function
    if texture is None or texture.color_ramp is None:
        return ()
    ramp = texture.color_ramp
    return (ramp.interpolation, ramp.color_mode, ramp.hue_interpolation,
            tuple((e.position, tuple(e.color)) for e in ramp.elements))


def view_key(region, region_3d, placement: Placement) -> tuple:
    """Everything the preview image depends on: when any of it changes, the preview restarts."""
    obj = placement.obj
    s = obj.neuvol
    return (region.width, region.height, tuple(map(tuple, region_3d.view_matrix)),
            tuple(map(tuple, region_3d.window_matrix)), placement.matrix_world.tobytes(), _generation[0],
            float(obj.get(OFFSET_KEY, 0.0)), _ramp_key(obj), preview_version(obj),
            (s.mode, s.density_scale, s.step_size, s.iso_value, s.shading))


def make_render_job(placement: Placement, region, region_3d):
    """Everything bpy-side is read now; the returned job(scale) -> job(keep_going) runs anywhere."""
    obj = placement.obj
    asset = preview_asset(obj)
    tf = transfer_function(obj)
    box = box_to_world(placement.matrix_world)
    settings = composite_settings(obj, threads=1)
    cameras = {s: view_camera(region, region_3d, s) for s in SCALES}
    renderer = asset_renderer(asset, "preview")
    time = object_time(obj, asset=asset)

    def for_scale(scale):
        def job(keep_going):
            result = renderer.render(cameras[scale], tf, settings, box, time, progress=lambda _r, _f: keep_going())
            return (result.rgba, result.depth) if result.complete else None
        return job

    return for_scale


_shaders: dict[bool, object] = {}  # compares depth itself -> the shader
_shader_failed: list[str] = []


def writes_depth() -> bool:
    """Whether the preview shader may write gl_FragDepth: on OpenGL always, on Metal and Vulkan only
    declared (`depth_write`, 4.5+; 4.2 on a Mac has neither). Without it the shader compares depths
    itself against a copy of the framebuffer's depth, read back at each draw: slower, the same picture."""
    return gpu.platform.backend_type_get() == "OPENGL" or hasattr(gpu.types.GPUShaderCreateInfo, "depth_write")


def preview_shader(compare_depth: bool = False):
    """The depth-tested preview shader (glsl/preview.*), built once per way of testing depth."""
    if compare_depth not in _shaders:
        info = gpu.types.GPUShaderCreateInfo()
        interface = gpu.types.GPUStageInterfaceInfo("neuvol_preview")
        interface.smooth("VEC2", "uv")
        info.vertex_in(0, "VEC2", "pos")
        info.vertex_out(interface)
        info.sampler(0, "FLOAT_2D", "image")
        info.sampler(1, "FLOAT_2D", "window_depth")
        info.sampler(2, "FLOAT_3D", "display_lut")
        if compare_depth:
            info.sampler(3, "FLOAT_2D", "scene_depth")
            info.define("COMPARE_DEPTH", "1")
        info.push_constant("FLOAT", "exposure_scale")
        info.push_constant("FLOAT", "inverse_gamma")
        info.push_constant("BOOL", "srgbTarget")  # Blender sets it at bind: the framebuffer stores sRGB
        info.define("LUT_SIZE", str(display.SIZE))
        info.define("LUT_LOG_MIN", repr(display.LOG_MIN))
        info.define("LUT_LOG_MAX", repr(display.LOG_MAX))
        info.fragment_out(0, "VEC4", "color")
        if not compare_depth and hasattr(info, "depth_write"):  # Metal and Vulkan need gl_FragDepth declared (4.5+)
            info.depth_write("ANY")
        info.vertex_source((GLSL_DIR / "preview.vert").read_text())
        info.fragment_source((GLSL_DIR / "preview.frag").read_text())
        _shaders[compare_depth] = gpu.shader.create_from_info(info)
    return _shaders[compare_depth]


def _framebuffer_depth():
    """A texture of the bound framebuffer's depth over the current viewport (writes_depth's fallback)."""
    x, y, w, h = gpu.state.viewport_get()
    depth = gpu.state.active_framebuffer_get().read_depth(x, y, w, h)
    depth.dimensions = w * h
    return gpu.types.GPUTexture((w, h), format="R32F", data=depth)


def window_depth(depth: np.ndarray, projection) -> np.ndarray:
    """The depth-buffer values ([0, 1], OpenGL's convention) of view depths under `projection`
    (the view's window matrix); +inf (never reached the depth threshold) is the far plane, in
    front of the world and behind every mesh."""
    p = np.array(projection, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    far = ~np.isfinite(d)
    d = np.where(far, 1.0, d)
    z = (p[2, 3] - p[2, 2] * d) / (p[3, 3] - p[3, 2] * d)  # clip z / clip w of (0, 0, -d, 1)
    return np.where(far, 1.0, np.clip(z * 0.5 + 0.5, 0.0, 1.0)).astype(np.float32)


def _textures(rgba: np.ndarray, depth: np.ndarray, projection):
    h, w = rgba.shape[:2]
    colour = np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel()
    z = np.ascontiguousarray(window_depth(depth, projection)[::-1]).ravel()
    return (gpu.types.GPUTexture((w, h), format="RGBA32F", data=gpu.types.Buffer("FLOAT", colour.size, colour)),
            gpu.types.GPUTexture((w, h), format="R32F", data=gpu.types.Buffer("FLOAT", z.size, z)))


def draw_preview(rgba: np.ndarray, depth: np.ndarray, projection, colour: display.DisplaySettings, lut,
                 textures=()) -> tuple:
    """Draw a (h, w, 4) premultiplied scene-linear image with its view depth over the whole
    framebuffer region, depth-tested against what is drawn there (`projection`: the view's window
    matrix) and colour-managed by `colour` (its `lut`: display.lut). Returns the GPU textures, for
    reuse while the image and view are unchanged."""
    textures = textures or _textures(rgba, depth, projection)
    compare_depth = not writes_depth()
    shader = preview_shader(compare_depth)
    batch = batch_for_shader(shader, "TRI_STRIP", {"pos": ((-1, -1), (1, -1), (-1, 1), (1, 1))})
    shader.bind()
    shader.uniform_sampler("image", textures[0])
    shader.uniform_sampler("window_depth", textures[1])
    scene_depth = _framebuffer_depth() if compare_depth else None  # held until drawn: a freed texture reads 0
    if scene_depth is not None:
        shader.uniform_sampler("scene_depth", scene_depth)
    shader.uniform_sampler("display_lut", lut)
    shader.uniform_float("exposure_scale", 2.0 ** colour.exposure)
    shader.uniform_float("inverse_gamma", 1.0 / max(colour.gamma, 1e-3))
    gpu.state.blend_set("ALPHA_PREMULT")
    gpu.state.depth_test_set("NONE" if compare_depth else "LESS_EQUAL")
    gpu.state.depth_mask_set(False)
    batch.draw(shader)
    gpu.state.depth_test_set("NONE")
    gpu.state.blend_set("NONE")
    return textures


_stopped: dict[int, tuple] = {}  # object session_uid -> the asset version whose preview failed


def draw_callback() -> None:
    """Draws must never raise (and may not write to data-blocks): a failing object's preview is
    stopped until its asset changes, a failing shader stops every preview, each said once."""
    context = bpy.context
    region, region_3d = context.region, context.region_data
    if region is None or region_3d is None or _shader_failed:
        return
    shown = placements(context.view_layer.depsgraph, lambda o: is_neural(o) and o.neuvol.show_overlay and has_preview(o))
    colour = display.display_settings(context.scene, getattr(context.space_data, "shading", None))
    lut = display.lut_for_drawing(colour) if shown else None
    for placement in shown:  # each object and each instance of it (collection, Geometry Nodes, particles)
        obj = placement.obj
        if _stopped.get(obj.session_uid) == preview_version(obj):
            continue
        preview = _previews.setdefault((region.as_pointer(), obj.session_uid, placement.key), Preview())
        now = preview.drawn_at = time.monotonic()
        try:
            key = view_key(region, region_3d, placement)
            renderer = asset_renderer(preview_asset(obj), "preview")
            on_gpu = renderer.main_thread and preview.march(key, renderer, region, region_3d, placement, now)
            if not on_gpu:
                preview.marched = None
                preview.request(key, lambda scale, p=placement: make_render_job(p, region, region_3d)(scale))
        except Exception as err:  # noqa: BLE001 - a broken asset must not break viewport drawing
            _stopped[obj.session_uid] = preview_version(obj)
            notice_once(f"viewport preview of {obj.name} stopped: {err}")
            continue
        _follow()
        if on_gpu:
            try:
                draw_preview(None, None, region_3d.window_matrix, colour, lut,
                             (preview.marched.rgba, preview.marched.window_depth))
            except Exception as err:  # noqa: BLE001 - as below
                _shader_failed.append(str(err))
                notice_once(f"viewport previews are off: the preview shader failed on this GPU ({err})")
                return
            continue
        if preview.rgba is None:
            continue
        if preview.texture_of != preview.serial:
            preview.textures, preview.texture_of = (), preview.serial
        try:
            preview.textures = draw_preview(preview.rgba, preview.depth, region_3d.window_matrix, colour, lut,
                                            preview.textures)
        except Exception as err:  # noqa: BLE001 - e.g. a GPU backend that rejects the shader
            _shader_failed.append(str(err))
            notice_once(f"viewport previews are off: the preview shader failed on this GPU ({err})")
            return


def _follow() -> None:
    if not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=0.2)


def prune(now: float | None = None) -> None:
    """Drop previews that were not drawn lately (the object was hidden, the view closed)."""
    now = time.monotonic() if now is None else now
    for key, preview in list(_previews.items()):
        if now - preview.drawn_at > FORGET_AFTER_S:
            preview.cancel.set()
            del _previews[key]


def _tick() -> float | None:
    """Timer: redraw viewports while a preview pass is running or due; stops when none is."""
    if _handle is None:
        return None
    prune()
    if not any(p.pending() for p in _previews.values()):
        return None
    redraw("VIEW_3D")
    return 0.2


def invalidate() -> None:
    """A Look setting changed: every preview restarts from the coarse pass."""
    _generation[0] += 1


def register() -> None:
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(draw_callback, (), "WINDOW", "POST_VIEW")


def unregister() -> None:
    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    for preview in _previews.values():
        preview.cancel.set()
    _previews.clear()
    display.unregister()
