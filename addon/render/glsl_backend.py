"""The GLSL ray marcher on Blender's GPU (any vendor: OpenGL, Metal, Vulkan), through the `gpu`
module: shaders from glsl/ built once per network variant (core/backends/glsl.py: the network's
shape, mode and shading) and shared by every asset, object, training snapshot and retrain of that
shape; the asset's latent grids and weights uploaded once; a frame marched into offscreen
textures, which the viewport overlay draws as they are (no read-back) and Render Neural Volume
reads back, tile by tile. The frame's textures, framebuffer and uniform buffer are made once per
size and updated in place after that (the transfer-function and skip textures when they change).

Registered as the "gpu" backend of core/backends (`BACKEND`, at `register()`). Everything here runs on
Blender's main thread, where its GPU context is: the backend says so (`main_thread`), and the
callers (the overlay's draw handler, the render operator) call it there.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass

import bpy
import gpu
import numpy as np
from gpu_extras.batch import batch_for_shader

from ...core import backends
from ...core.backends import glsl
from ...core.errors import BackendError, KernelCompileError
from ...core.render.cpu_renderer import RenderResult, RenderSettings
from ...core.render.frame_setup import check_box, empty_bricks, skip_distances

MAX_TARGETS = 16  # frame texture sets kept per renderer (a few views x scales x placements)
TILE = 1024  # largest offscreen tile: one draw per tile keeps each under GPU watchdogs (Windows: 2 s)
SOFTWARE = ("llvmpipe", "softpipe", "swiftshader", "swrast", "basic render", "software")


def _texture(size: tuple, fmt: str, data: np.ndarray | None = None):
    """A GPU texture; the GPU module's own failures (out of GPU memory, a size past its limits)
    become BackendError, which "auto" answers by rendering on the CPU."""
    try:
        if data is None:
            return gpu.types.GPUTexture(size, format=fmt)
        flat = np.ascontiguousarray(data, dtype=np.float32).ravel()
        return gpu.types.GPUTexture(size, format=fmt, data=gpu.types.Buffer("FLOAT", flat.size, flat))
    except (RuntimeError, SystemError, ValueError) as exc:
        raise BackendError(f"Blender's GPU module could not make a {'x'.join(map(str, size))} {fmt} texture: "
                           f"{' '.join(str(exc).split())}") from None


def _read(texture, h: int, w: int, channels: int) -> np.ndarray:
    buf = texture.read()
    buf.dimensions = h * w * channels
    return np.frombuffer(buf, dtype=np.float32).reshape(h, w, channels).copy()


_shaders: dict = {}  # GlslVariant -> GPUShader, for every renderer
compiles = [0]       # how many shaders were built (the tests count them)


def _quad(shader):
    return batch_for_shader(shader, "TRI_STRIP", {"pos": ((-1, -1), (1, -1), (-1, 1), (1, 1))})


def gpu_status() -> tuple[bool, str]:
    """Whether Blender's GPU module can draw here (not in a background Blender without a GPU
    context), and which GPU it is."""
    try:
        vendor, renderer = gpu.platform.vendor_get(), gpu.platform.renderer_get()
        _texture((1, 1), "RGBA32F")
    except Exception as exc:  # noqa: BLE001 - no GPU context raises a plain SystemError/RuntimeError
        return False, f"Blender has no GPU context here ({' '.join(str(exc).split()) or type(exc).__name__})"
    return True, f"Blender's GPU module on {renderer} ({vendor}, {gpu.platform.backend_type_get()})"


_woken: list[bool] = []


def wake_background_gpu() -> bool:
    """A GPU context for a background Blender (a farm node's `blender -b`): none exists there until
    a GPU engine renders, so Cycles frames would always march on the CPU. A 4x4 Workbench render of
    a scratch scene makes one (what the tests do); every app handler is set aside meanwhile, so
    neither the artist's nor ours sees that render. Tried once per process; whether the GPU module
    can draw now."""
    if _woken or not bpy.app.background or gpu_status()[0]:
        return gpu_status()[0]
    _woken.append(True)
    handlers = {name: list(h) for name in dir(bpy.app.handlers)
                if isinstance(h := getattr(bpy.app.handlers, name), list)}
    for name in handlers:
        getattr(bpy.app.handlers, name).clear()
    scene = bpy.data.scenes.new("neuvol GPU start")
    camera = bpy.data.cameras.new("neuvol GPU start")
    try:
        scene.render.engine = "BLENDER_WORKBENCH"
        scene.render.resolution_x = scene.render.resolution_y = 4
        scene.camera = bpy.data.objects.new("neuvol GPU start", camera)
        scene.collection.objects.link(scene.camera)
        bpy.ops.render.render(scene=scene.name)
    except Exception:  # noqa: BLE001 - no GPU to be had here: the CPU renders, as before
        pass
    finally:
        if scene.camera is not None:
            bpy.data.objects.remove(scene.camera)
        bpy.data.cameras.remove(camera)
        bpy.data.scenes.remove(scene)
        for name, functions in handlers.items():
            getattr(bpy.app.handlers, name).extend(functions)
    return gpu_status()[0]


def auto_status() -> tuple[bool, str]:
    """Whether "auto" should take the GPU module: not on a software rasteriser (Mesa's llvmpipe,
    SwiftShader, Windows' basic renderer), where the CPU renderer is several times faster and
    does not block Blender while it works."""
    ok, why = gpu_status()
    if not ok:
        return ok, why
    name = gpu.platform.renderer_get()
    if any(s in name.lower() for s in SOFTWARE):
        return False, f"Blender's GPU is the software rasteriser {name}: the CPU renderer is faster"
    return True, why


@dataclass
class Marched:
    """One frame on the GPU: premultiplied RGBA, view depth and depth-buffer value textures."""

    rgba: object
    depth: object
    window_depth: object


class GlslRenderer:
    """One asset on the GPU: `render()` like core/render/cpu_renderer.render (read back), `march()` into
    textures for the overlay."""

    def __init__(self, asset):
        self.asset = asset
        cfg = asset.config
        self._latent = []
        for g in asset.grids:
            if cfg.latent_features:
                texels = glsl.latent_texels(g)
                d, h, w, _ = texels.shape
                self._latent.append(_texture((w, h, d), "RGBA8", texels))
            else:
                self._latent.append(_texture((1, 1, 1), "RGBA8", np.zeros(4)))
        self._weights = None
        self._net = None
        self._targets: dict = {}   # (slot, w, h) -> (Marched, its framebuffer), the most recent last
        self._ubo = None           # the frame's uniform buffer, updated per draw
        self._inputs: dict = {}    # "tf" / "skip" -> (content key, texture)

    def close(self) -> None:
        self._latent, self._weights, self._net, self._targets, self._ubo, self._inputs = [], None, None, {}, None, {}

    def _weights_resource(self, v: glsl.GlslVariant):
        if v.weights_in_ubo:
            if self._net is None:
                self._net = gpu.types.GPUUniformBuf(glsl.net_ubo(self.asset))
            return self._net
        if self._weights is None:
            texels = glsl.weight_texels(self.asset)
            self._weights = _texture((texels.shape[1], texels.shape[0]), "RGBA32F", texels)
        return self._weights

    def shader(self, v: glsl.GlslVariant):
        """The variant's shader, built once for all renderers; a compile failure is a
        KernelCompileError with the compiler's log ("auto" falls back to the CPU with it, once)."""
        if v not in _shaders:
            info = gpu.types.GPUShaderCreateInfo()
            info.typedef_source(glsl.typedefs(v))
            info.uniform_buf(0, "FrameData", "frame")
            if v.weights_in_ubo:
                info.uniform_buf(1, "NetData", "net")
            else:
                info.sampler(4, "FLOAT_2D", "weights")
            info.sampler(0, "FLOAT_3D", "latent_a")
            info.sampler(1, "FLOAT_3D", "latent_b")
            info.sampler(2, "FLOAT_1D", "tf")
            info.sampler(3, "FLOAT_3D", "skip")
            info.vertex_in(0, "VEC2", "pos")
            info.fragment_out(0, "VEC4", "color")
            info.fragment_out(1, "FLOAT", "depth_view")
            info.fragment_out(2, "FLOAT", "depth_window")
            info.vertex_source(glsl.vertex_source())
            info.fragment_source(glsl.fragment_source(v))
            try:
                _shaders[v] = gpu.shader.create_from_info(info)
            except Exception as exc:  # noqa: BLE001 - Blender raises a plain Exception with the log
                raise KernelCompileError(f"Blender's GPU module rejected {v.name}", str(exc)) from None
            compiles[0] += 1
        return _shaders[v]

    def _input(self, name: str, size: tuple, fmt: str, data: np.ndarray):
        """A small input texture, made again only when its content changes."""
        key = (size, fmt, hash(np.ascontiguousarray(data, dtype=np.float32).tobytes()))
        kept = self._inputs.get(name)
        if kept is None or kept[0] != key:
            kept = self._inputs[name] = (key, _texture(size, fmt, data))
        return kept[1]

    def _prepare(self, camera, tf, settings, box, time):
        """The shader and this frame's resources (uniform buffer contents without the tile)."""
        settings = settings if settings is not None else RenderSettings()
        settings.validate()
        if settings.gradient_method != "fd" and (settings.shading or settings.mode == "iso"):
            raise BackendError(f"the GLSL marcher computes gradients by finite differences, not "
                               f"{settings.gradient_method!r}")
        box = check_box(np.eye(4) if box is None else box)
        v = glsl.variant_for(self.asset.config, settings.mode, settings.shading)
        shader = self.shader(v)
        texture = tf.texture()
        skip = skip_distances(empty_bricks(self.asset.bricks, tf, settings, texture))
        a, b, _, _ = self.asset.time_weights(time)
        frame = glsl.frame_ubo(v, self.asset, camera, tf, settings, box, time, skip)
        tf_tex = self._input("tf", (texture.shape[0],), "RGBA32F", texture)
        skip_tex = (self._input("skip", skip.shape[::-1], "R32F", skip.astype(np.float32)) if skip is not None
                    else self._input("skip", (1, 1, 1), "R32F", np.zeros(1)))
        return v, shader, frame, (self._latent[a], self._latent[b], tf_tex, skip_tex)

    def _target(self, slot, w: int, h: int):
        """The slot's w x h frame textures and their framebuffer, made once: a marched frame stays
        valid until the slot's next march of that size (the one drawn next). The least recently
        used beyond MAX_TARGETS are let go (previews of closed views)."""
        key = (slot, w, h)
        target = self._targets.pop(key, None)
        if target is None:
            marched = Marched(_texture((w, h), "RGBA32F"), _texture((w, h), "R32F"), _texture((w, h), "R32F"))
            target = (marched, gpu.types.GPUFrameBuffer(color_slots=(marched.rgba, marched.depth,
                                                                     marched.window_depth)))
        self._targets[key] = target
        while len(self._targets) > MAX_TARGETS:
            self._targets.pop(next(iter(self._targets)))
        return target

    def _draw_tile(self, v, shader, frame: bytes, textures, x0: int, y0: int, w: int, h: int, slot=None) -> Marched:
        marched, fb = self._target(slot, w, h)
        data = glsl.with_tile(frame, x0, y0)
        if self._ubo is None:
            self._ubo = gpu.types.GPUUniformBuf(data)
        else:
            self._ubo.update(data)
        with fb.bind():
            fb.clear(color=(0.0, 0.0, 0.0, 0.0))
            gpu.state.depth_test_set("NONE")  # 4.2 leaves it on after a render
            gpu.state.depth_mask_set(False)
            gpu.state.blend_set("NONE")
            shader.bind()
            shader.uniform_block("frame", self._ubo)
            resource = self._weights_resource(v)
            if v.weights_in_ubo:
                shader.uniform_block("net", resource)
            else:
                shader.uniform_sampler("weights", resource)
            for name, tex in zip(("latent_a", "latent_b", "tf", "skip"), textures):
                shader.uniform_sampler(name, tex)
            _quad(shader).draw(shader)
        return marched

    def march(self, camera, tf, settings=None, box_to_world=None, time: float | None = None, slot=None) -> Marched:
        """The frame into GPU textures, for drawing (the overlay): one draw, however large."""
        v, shader, frame, textures = self._prepare(camera, tf, settings, box_to_world, time)
        return self._draw_tile(v, shader, frame, textures, 0, 0, camera.width, camera.height, slot)

    def render(self, camera, tf, settings=None, box_to_world=None, time: float | None = None):
        """RenderResult like core.render.cpu_renderer.render (premultiplied RGBA rows top-down, view depth,
        inf where nothing was reached), marched in tiles of at most TILE^2 and read back."""
        start = _time.perf_counter()
        w, h = camera.width, camera.height
        tile = min(TILE, gpu.capabilities.max_texture_size_get())
        v, shader, frame, textures = self._prepare(camera, tf, settings, box_to_world, time)
        colour = np.zeros((h, w, 4), np.float32)
        depth = np.zeros((h, w), np.float32)
        for y0 in range(0, h, tile):
            for x0 in range(0, w, tile):
                tw, th = min(tile, w - x0), min(tile, h - y0)
                m = self._draw_tile(v, shader, frame, textures, x0, y0, tw, th)
                colour[y0:y0 + th, x0:x0 + tw] = _read(m.rgba, th, tw, 4)
                depth[y0:y0 + th, x0:x0 + tw] = _read(m.depth, th, tw, 1)[..., 0]
        colour, depth = colour[::-1], depth[::-1]  # GL rows are bottom-up
        depth = np.where(depth >= glsl.NO_DEPTH * 0.5, np.inf, depth).astype(np.float32)
        return RenderResult(np.ascontiguousarray(colour), np.ascontiguousarray(depth), 0,
                            _time.perf_counter() - start, True)


BACKEND = backends.Backend(
    "gpu", "GPU", "Blender's GPU module, any vendor (OpenGL, Metal, Vulkan); decoding stays on the CPU",
    gpu_status, None, GlslRenderer, main_thread=True, auto_status=auto_status)
"""After "cuda" in the registry: "auto" takes CUDA first."""


def register() -> None:
    if BACKEND.name not in backends.devices():
        backends.register(BACKEND)


def unregister() -> None:
    _shaders.clear()
    if BACKEND.name in backends.devices():
        backends.unregister(BACKEND.name)
