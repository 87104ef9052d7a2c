"""Neural volumes in every frame Blender renders: F12, Ctrl+F12, `blender -b scene.blend -f N`,
`-a`, frame ranges, a farm node with nothing but the .blend and the asset.

Each neural object renders one of two ways (`obj.neuvol.final_render`, addon/render/selection.py):
- "neural": at `render_pre` of every frame the object is rendered from the scene camera at that
  frame (the scene is evaluated at the frame first, so camera and object motion, sequence time
  with Frame Offset, camera switches by markers all hold), at the render's resolution,
  percentage, pixel aspect and border, on the Render Device; `compositing.py` puts it into the
  render by depth. The compositor runs after the engine, so each frame's images are in place
  before it reads them.
- "native": at `render_pre` (and on frame changes in the viewport) the asset's frame is decoded
  into a VDB that the object's native Volume object shows (`native_volume.py`), so Cycles and
  EEVEE light it like any smoke cache.

Which objects: those the view layer renders, as Blender decides for its own objects
(addon/render/selection.py).

Threads: `blender -b` and scripts' `bpy.ops.render.render()` call the handlers on the main
thread. An interactive render calls them on its render thread, where the scene must not be
evaluated: the per-frame set-up (evaluation, images, nodes) is then handed to the main thread
through a timer, while the marching itself stays on the render thread (CPU) so Blender stays
responsive.
"""
from __future__ import annotations

import threading

import bpy
import numpy as np

from ...core.errors import NeuvolError
from ...core.render.camera import Camera
from ..reporting import notice_once
from ..scene.scene_time import object_time
from ..scene.storage import load_object_asset
from . import compositing, native_volume
from .images import store_image
from .inputs import object_box, render_settings, scene_camera, transfer_function
from .renderer_cache import asset_renderer, clear_purpose
from .selection import NEURAL, final_objects, neural_objects
# The depth a neural render is composited at: where its opacity first reaches 0.1 %, i.e. where the
# volume starts. At the renderer's 0.1 thin smoke would count as far away and vanish behind any
# wall; this way a surface inside a volume is seen through all of it instead of poking out.
COMPOSITE_DEPTH_THRESHOLD = 1e-3
MAIN_THREAD_WAIT_S = 60.0

_saved: dict[str, compositing.Saved] = {}
_layers: dict[str, dict[str, compositing.Layer]] = {}


def render_window(scene) -> tuple[int, int, tuple[int, int, int, int], bool]:
    """(width, height, (x0, y0, x1, y1) of the border in pixels from the bottom left, crop) as
    Blender computes them (the border's edges truncated to whole pixels)."""
    r = scene.render
    w = max(1, int(r.resolution_x * r.resolution_percentage / 100))
    h = max(1, int(r.resolution_y * r.resolution_percentage / 100))
    if not r.use_border:
        return w, h, (0, 0, w, h), False
    x0, x1 = int(r.border_min_x * w), int(r.border_max_x * w)
    y0, y1 = int(r.border_min_y * h), int(r.border_max_y * h)
    if x1 <= x0 or y1 <= y0:
        return w, h, (0, 0, w, h), False
    return w, h, (x0, y0, x1, y1), r.use_crop_to_border


def window_camera(camera, width: int, height: int, rect: tuple[int, int, int, int]):
    """The part `rect` (pixels, from the bottom left) of a width x height camera, as a camera of
    its own: the projection followed by the map of that window of NDC onto [-1, 1]."""
    x0, y0, x1, y1 = rect
    a = np.array([2 * x0 / width - 1, 2 * y0 / height - 1])
    b = np.array([2 * x1 / width - 1, 2 * y1 / height - 1])
    s = np.eye(4)
    s[0, 0], s[1, 1] = 2 / (b[0] - a[0]), 2 / (b[1] - a[1])
    s[0, 3], s[1, 3] = -(b[0] + a[0]) / (b[0] - a[0]), -(b[1] + a[1]) / (b[1] - a[1])
    return Camera(camera.view_matrix, s @ camera.projection_matrix, x1 - x0, y1 - y0)


class Shot:
    """One neural object at one frame: what its render needs, captured on the main thread."""

    def __init__(self, scene, obj, depsgraph, camera):
        evaluated = obj.evaluated_get(depsgraph)
        self.name = obj.name
        self.asset = load_object_asset(obj)
        self.tf = transfer_function(obj)
        self.settings = render_settings(obj, depth_threshold=COMPOSITE_DEPTH_THRESHOLD)
        self.box, self.time = object_box(evaluated), object_time(obj, scene)
        self.camera = camera
        self.renderer = asset_renderer(self.asset, "final")  # here: a GPU backend is set up on the main thread
        self.result = None


def _frame_camera(scene, depsgraph):
    """The scene camera at this frame, the full frame's size and the part Blender renders."""
    camera = scene_camera(scene, depsgraph)
    w, h, rect, crop = render_window(scene)
    return camera, (w, h, rect, crop), window_camera(camera, w, h, rect)


def _far(clip_end: float) -> float:
    """The depth of "nothing here": far away, yet in front of the background (Cycles writes 1e10
    there, EEVEE the clip end)."""
    return 0.999 * clip_end


def _write(layer: compositing.Layer, rgba: np.ndarray, depth: np.ndarray) -> None:
    """Pixels into the layer's two Images (rows top-down as the renderer gives them)."""
    z = np.repeat(depth[..., None], 4, axis=2)
    z[..., 3] = 1.0
    for image, px in ((layer.rgba, rgba), (layer.depth, z)):
        image.pixels.foreach_set(np.ascontiguousarray(px[::-1], dtype=np.float32).ravel())
        image.update()


def _frame_pixels(shot: Shot | None, window, clip_end: float) -> tuple[np.ndarray, np.ndarray]:
    """(rgba, depth) the size of the render result (the full frame with the border's part filled
    in, or the border alone when cropped); nothing where `shot` is None (not rendered here)."""
    w, h, (x0, y0, x1, y1), crop = window
    size = (y1 - y0, x1 - x0) if crop else (h, w)
    rgba, depth = np.zeros((*size, 4), np.float32), np.full(size, _far(clip_end), np.float32)
    if shot is not None:
        part = np.where(np.isfinite(shot.result.depth), shot.result.depth, _far(clip_end))
        rows, cols = (slice(None), slice(None)) if crop else (slice(h - y1, h - y0), slice(x0, x1))
        rgba[rows, cols], depth[rows, cols] = shot.result.rgba, part
    return rgba, depth


def _on_main_thread(fn):
    """fn() on Blender's main thread: directly when this is it, else through a timer while this
    (render) thread waits."""
    if threading.current_thread() is threading.main_thread():
        return fn()
    done, out = threading.Event(), {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised on the calling thread
            out["error"] = e
        done.set()
        return None

    bpy.app.timers.register(run, first_interval=0.0)
    if not done.wait(MAIN_THREAD_WAIT_S):
        raise RuntimeError("Blender's main thread did not answer; the neural volumes are left out of this frame")
    if "error" in out:
        raise out["error"]
    return out["value"]


def _evaluate(scene):
    """The scene evaluated at the frame being rendered (a render evaluates its own copy and
    leaves the scene's at the frame the artist was on)."""
    scene.frame_set(scene.frame_current, subframe=scene.frame_subframe)
    if bpy.context.scene == scene:
        return bpy.context.evaluated_depsgraph_get()
    return compositing.view_layer_of(scene).depsgraph


def prepare(scene) -> int:
    """At the start of a render: the compositor nodes and Images of every neural object that may
    show in it (the view layer's rule is applied per frame: visibility can be animated). They
    must be in place before the render starts: a compositor or Z pass set up at a frame's
    render_pre is taken up one frame late. How many objects."""
    objects = final_objects(scene, NEURAL)
    if not objects:
        return 0
    w, h, (x0, y0, x1, y1), crop = render_window(scene)
    width, height = (x1 - x0, y1 - y0) if crop else (w, h)
    blank = np.zeros((height, width, 4), np.float32)
    layers = [compositing.Layer(o.name, store_image(blank, compositing.PREFIX + o.name, pack=False),
                                store_image(blank, compositing.PREFIX + o.name + " depth", pack=False, data=True))
              for o in objects]
    _layers[scene.name] = {layer.name: layer for layer in layers}
    _saved[scene.name] = compositing.set_up(scene, layers)
    return len(layers)


def render_neural(scene) -> int:
    """This frame's renders of the scene's neural objects into their Images; how many rendered."""
    layers = _layers.get(scene.name)
    if not layers:
        return 0

    def capture():
        view_layer = compositing.view_layer_of(scene)
        objects = [o for o in neural_objects(scene, view_layer, NEURAL) if o.name in layers]
        if not objects or scene.camera is None:
            return [], render_window(scene), scene.camera.data.clip_end if scene.camera else 1000.0
        depsgraph = _evaluate(scene)
        _camera, window, part = _frame_camera(scene, depsgraph)
        return [Shot(scene, o, depsgraph, part) for o in objects], window, scene.camera.data.clip_end

    shots, window, clip_end = _on_main_thread(capture)
    for shot in shots:
        march = lambda s=shot: s.renderer.render(s.camera, s.tf, s.settings, s.box, s.time)  # noqa: E731
        shot.result = _on_main_thread(march) if shot.renderer.main_thread else march()

    def publish():
        by_name = {s.name: s for s in shots}
        for name, layer in layers.items():
            _write(layer, *_frame_pixels(by_name.get(name), window, clip_end))

    _on_main_thread(publish)
    return len(shots)


def finish(scene) -> None:
    """After the last frame (or a cancel): our nodes and images go, the scene's compositor and
    passes are as they were, and the final renderers free their memory (GPU included)."""
    compositing.tear_down(scene, _saved.pop(scene.name, None))
    _layers.pop(scene.name, None)
    for image in list(bpy.data.images):
        if image.name.startswith(compositing.PREFIX):
            bpy.data.images.remove(image)
    clear_purpose("final")


def _report(e: Exception) -> None:
    notice_once(f"neural volumes left out of the render: {e}" if isinstance(e, NeuvolError)
                else f"neural volumes left out of the render: {type(e).__name__}: {e}")


@bpy.app.handlers.persistent
def on_render_init(scene, *_args) -> None:
    try:
        _on_main_thread(lambda: prepare(scene))
    except Exception as e:  # noqa: BLE001 - a handler must not stop the render; say why once per text
        _report(e)


@bpy.app.handlers.persistent
def on_render_pre(scene, *_args) -> None:
    try:
        _on_main_thread(lambda: native_volume.show_frames(scene, render=True))
        render_neural(scene)
    except Exception as e:  # noqa: BLE001 - a handler must not stop the render; say why once per text
        _report(e)


@bpy.app.handlers.persistent
def on_render_end(scene, *_args) -> None:
    _on_main_thread(lambda: finish(scene))


HANDLERS = (("render_init", on_render_init), ("render_pre", on_render_pre), ("render_complete", on_render_end),
            ("render_cancel", on_render_end))
