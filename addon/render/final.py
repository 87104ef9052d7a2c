"""Neural volumes in every frame Blender renders: F12, Ctrl+F12, `blender -b scene.blend -f N`,
`-a`, frame ranges, a farm node with nothing but the .blend.

Each neural object renders one of two ways (`obj.neuvol.final_render`, addon/render/selection.py):
- "neural": ray-marched from the scene camera at the render's resolution, percentage, pixel aspect
  and border, on the Render Device, and laid into the render by `compositing.py`;
- "native": at `render_pre` the asset's frame is decoded into a VDB that the object's native Volume
  object shows (`native_volume.py`), so Cycles and EEVEE light it like any smoke cache.

When, and with which evaluation. Blender renders a frame as: render_pre, then per view layer the
render's own depsgraph is evaluated at the frame (in render mode) and `frame_change_post` is called
with it, the engine renders that layer; then the compositor runs and render_post follows. At each
view layer's `frame_change_post` this module takes the neural placements that depsgraph shows
(instances included: addon/render/selection.py), marches them with the evaluated camera and
object matrices in SLABS slabs of view depth, merges the placements per slab into the layer's
Images, and the compositor lays the slabs over the scene after the last layer (compositing.py). So nothing is evaluated twice (no `frame_set`: the artist's own frame handlers fire as
often as without the extension), and camera and object motion, Frame Offset and marker camera
switches are Blender's own evaluation of the frame.

Threads: `blender -b` and scripts' `bpy.ops.render.render()` call the handlers on the main
thread. An interactive render calls them on its render thread, where no Blender data may be
written: what must read or write data (asset look-up, Images, nodes, native volumes) is handed to
the main thread through a timer while the render thread waits; the marching itself stays on the
render thread (CPU) so Blender stays responsive.

GPU: in `blender -b` nothing creates a GPU context until a GPU engine renders; when the Render
Device would take Blender's GPU module, `load_post` makes one (glsl_backend.wake_background_gpu)
before the first frame, so a farm node's Cycles frames march on its GPU too.

Failures are per placement: one object that cannot render does not drop the others. Each is
reported (once per text in the UI); in a background render each is one stderr line naming the
object and the file, and the process then stops with exit status 1 before the frame is written,
so a farm never stores a frame without its volume — unless the preference *Background Renders: Go
On Without Failed Volumes* is set.
"""
from __future__ import annotations

import os
import sys
import threading

import bpy
import numpy as np

from ...core.backends import choose
from ...core.errors import NeuvolError
from ...core.render.camera import Camera
from ..package import preferences
from ..reporting import notice_once
from ..scene.objects import is_neural
from ..scene.placement import box_to_world
from ..scene.scene_time import object_time
from ..scene.storage import asset_file, load_object_asset
from . import compositing, glsl_backend, native_volume
from .images import store_image
from .inputs import composite_settings, scene_camera, transfer_function
from .renderer_cache import asset_renderer, clear_purpose, render_device
from .selection import NEURAL, Placement, placements, wanted

MAIN_THREAD_WAIT_S = 60.0
SLABS = 8
"""Slabs of view depth a frame's volumes are marched in (compositing.py lays each over the scene
as far as it is in front of the surface): the error at a surface inside a volume is at most the
part of one slab, linearly interpolated."""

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
    """One placement at one frame: what its render needs, captured on the main thread."""

    def __init__(self, scene, placement: Placement, camera):
        obj = placement.obj
        self.label = placement.label
        self.asset = load_object_asset(obj)
        self.tf = transfer_function(obj)
        self.settings = composite_settings(obj)
        self.box, self.time = box_to_world(placement.matrix_world), object_time(obj, scene)
        self.camera = camera
        self.renderer = asset_renderer(self.asset, "final")  # here: a GPU backend is set up on the main thread


def _frame_camera(scene, depsgraph):
    """The full frame's size and the part Blender renders, and the camera of that part at this frame."""
    camera = scene_camera(scene, depsgraph)
    w, h, rect, crop = render_window(scene)
    return (w, h, rect, crop), window_camera(camera, w, h, rect)


def _write(layer: compositing.Layer, slabs: list[np.ndarray], depth_range: tuple[float, float]) -> None:
    """The frame's slabs (rows top-down as the renderer gives them) and the depths they span
    (equal slabs from near to far) into the layer's Images."""
    for image, px in zip(layer.slabs, slabs):
        image.pixels.foreach_set(np.ascontiguousarray(px[::-1], dtype=np.float32).ravel())
        image.update()
    width, height = layer.range.size
    d0, d1 = depth_range
    thickness = (d1 - d0) / len(layer.slabs)
    values = np.array([d0, 1.0 / thickness if thickness > 0 else 0.0, 0.0, 1.0], np.float32)
    layer.range.pixels.foreach_set(np.tile(values, width * height))
    layer.range.update()


def merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Several premultiplied renders (rgba, depth; +inf where a ray never reached the depth
    threshold) as one: per pixel front to back by depth, each laid under the nearer ones."""
    rgba = np.stack([p[0] for p in parts]).astype(np.float32)
    if len(parts) > 1:
        depth = np.stack([p[1] for p in parts]).astype(np.float32)
        order = np.argsort(depth, axis=0, kind="stable")
        rgba = np.take_along_axis(rgba, order[..., None], axis=0)
    out = np.zeros_like(rgba[0])
    for layer in rgba:
        out += (1.0 - out[..., 3:]) * layer
    return out


def depth_range(camera: Camera, boxes: list[np.ndarray]) -> tuple[float, float]:
    """The view depths the boxes (normalised box -> world) span in front of the camera."""
    corners = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    depths = np.concatenate([camera.view_depth((corners @ box.T)[:, :3]) for box in boxes])
    near = camera.near_depth()
    return max(float(depths.min()), near), max(float(depths.max()), near)


def slab_bounds(near: float, far: float, count: int = SLABS) -> list[tuple[float, float]]:
    """`count` equal slabs of view depth from near to far."""
    edges = np.linspace(near, far, count + 1)
    return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:])]


def _frame_pixels(slabs: list[np.ndarray], window) -> list[np.ndarray]:
    """Each slab the size of the render result (the full frame with the border's part filled
    in, or the border alone when cropped) from its render of the border's part."""
    w, h, (x0, y0, x1, y1), crop = window
    out = []
    for part in slabs:
        if crop:
            out.append(part)
            continue
        full = np.zeros((h, w, 4), np.float32)
        full[h - y1:h - y0, x0:x1] = part
        out.append(full)
    return out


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


def _where(obj) -> str:
    path = asset_file(obj)
    return str(path) if path is not None else "embedded asset"


def prepare(scene) -> int:
    """At the start of a render: an Image pair per rendered view layer and the compositor nodes
    reading them, when any neural object may render (which ones is decided per frame and layer:
    visibility can be animated, instances come and go). They must be in place before the render
    starts: a compositor or Z pass set up during a frame is taken up one frame late. How many
    view layers."""
    if not any(wanted(o, NEURAL) for o in bpy.data.objects):
        return 0
    w, h, (x0, y0, x1, y1), crop = render_window(scene)
    blank = np.zeros(((y1 - y0, x1 - x0) if crop else (h, w)) + (4,), np.float32)
    layers = {}
    for vl in scene.view_layers:
        if vl.use:
            name = compositing.PREFIX + vl.name
            slabs = [store_image(blank, f"{name} slab {k}", pack=False) for k in range(SLABS)]
            layers[vl.name] = compositing.Layer(vl.name, slabs, store_image(blank, f"{name} depths", pack=False,
                                                                            data=True))
    _layers[scene.name] = layers
    _saved[scene.name] = compositing.set_up(scene, layers)
    return len(layers)


def render_layer(scene, depsgraph) -> tuple[int, list[str]]:
    """This frame's neural render of the view layer `depsgraph` renders, into its Images: how
    many placements rendered, and one message per placement that could not."""
    layer = _layers.get(scene.name, {}).get(depsgraph.view_layer.name)
    if layer is None:
        return 0, []
    failures: list[str] = []

    def capture():
        found = placements(depsgraph, lambda o: wanted(o, NEURAL))
        if not found or scene.camera is None:
            return [], render_window(scene)
        window, part = _frame_camera(scene, depsgraph)
        shots = []
        for placement in found:
            try:
                shots.append(Shot(scene, placement, part))
            except Exception as e:  # noqa: BLE001 - this placement fails alone, and is reported
                failures.append(f"neural volume {placement.label!r} ({_where(placement.obj)}) not rendered: "
                                f"{e if isinstance(e, NeuvolError) else f'{type(e).__name__}: {e}'}")
        return shots, window

    shots, window = _on_main_thread(capture)
    _w, _h, (x0, y0, x1, y1), _crop = window
    empty = np.zeros((y1 - y0, x1 - x0, 4), np.float32)
    slabs, span = [empty] * SLABS, (0.0, 0.0)
    if shots:
        camera = shots[0].camera
        span = depth_range(camera, [s.box for s in shots])
        bounds = slab_bounds(*span)
        parts: list[list] = [[] for _ in bounds]
        rendered = 0
        for shot in shots:
            own = depth_range(camera, [shot.box])
            try:
                for k, (near, far) in enumerate(bounds):
                    if far <= own[0] or near >= own[1]:
                        continue  # the slab misses this box
                    march = lambda s=shot, c=camera.depth_slab(near, far): s.renderer.render(  # noqa: E731
                        c, s.tf, s.settings, s.box, s.time)
                    result = _on_main_thread(march) if shot.renderer.main_thread else march()
                    parts[k].append((result.rgba, result.depth))
                rendered += 1
            except Exception as e:  # noqa: BLE001 - as above
                failures.append(f"neural volume {shot.label!r} not rendered: {type(e).__name__}: {e}")
        slabs = [merge(p) if p else empty for p in parts]
    else:
        rendered = 0
    _on_main_thread(lambda: _write(layer, _frame_pixels(slabs, window), span))
    return rendered, failures


def finish(scene) -> None:
    """After the last frame (or a cancel): our nodes and images go, the scene's compositor and
    passes are as they were, and the final renderers free their memory (GPU included)."""
    compositing.tear_down(scene, _saved.pop(scene.name, None))
    _layers.pop(scene.name, None)
    for image in list(bpy.data.images):
        if image.name.startswith(compositing.PREFIX):
            bpy.data.images.remove(image)
    clear_purpose("final")


def keeps_going() -> bool:
    """Whether a background render goes on without the volumes that failed (the preference)."""
    prefs = preferences()
    return bool(prefs is not None and prefs.keep_rendering_on_errors)


def fail(messages: list[str]) -> None:
    """Report failed volumes: once per text in the UI and console; in a background render one
    stderr line each, and then the process stops with status 1 before the frame is written
    (unless the artist opted out), so a farm neither stores nor reports as done a frame without them."""
    for message in messages:
        notice_once(message)
    if not messages or not bpy.app.background:
        return
    for message in messages:
        print(f"neuvol: error: {message}", file=sys.stderr)
    if keeps_going():
        return
    print("neuvol: error: render stopped (exit status 1); set the extension's preference 'Background Renders: "
          "Go On Without Failed Volumes' to render without them", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(1)


def _reason(e: Exception) -> str:
    return str(e) if isinstance(e, NeuvolError) else f"{type(e).__name__}: {e}"


@bpy.app.handlers.persistent
def on_render_init(scene, *_args) -> None:
    try:
        _on_main_thread(lambda: prepare(scene))
    except Exception as e:  # noqa: BLE001 - a handler must not raise; the failure is reported
        fail([f"neural volumes not set up for the render: {_reason(e)}"])


@bpy.app.handlers.persistent
def on_render_pre(scene, *_args) -> None:
    try:
        _on_main_thread(lambda: native_volume.show_frames(scene, render=True))
    except native_volume.FramesFailed as e:
        fail(e.messages)
    except Exception as e:  # noqa: BLE001 - as above
        fail([f"native volumes not shown: {_reason(e)}"])


@bpy.app.handlers.persistent
def on_layer_evaluated(scene, depsgraph=None) -> None:
    """frame_change_post: with a render's depsgraph, that view layer's neural render."""
    if depsgraph is None or depsgraph.mode != "RENDER" or scene.name not in _layers:
        return
    try:
        _count, failures = render_layer(scene, depsgraph)
    except Exception as e:  # noqa: BLE001 - as above
        failures = [f"neural volumes not rendered in view layer {depsgraph.view_layer.name!r}: {_reason(e)}"]
    fail(failures)


@bpy.app.handlers.persistent
def on_render_end(scene, *_args) -> None:
    _on_main_thread(lambda: finish(scene))


@bpy.app.handlers.persistent
def on_load_post(*_args) -> None:
    """A farm node (`blender -b shot.blend ...`): when the Render Device would take Blender's GPU
    module (GPU, or Auto with nothing faster usable), give the process a GPU context before the
    render starts, which nothing else does in the background (glsl_backend.wake_background_gpu)."""
    if not bpy.app.background or not any(is_neural(o) for o in bpy.data.objects):
        return
    device = render_device()
    try:
        wants_gpu = device == glsl_backend.BACKEND.name or (device == "auto" and choose("auto") is None)
    except NeuvolError:
        return
    if wants_gpu:
        glsl_backend.wake_background_gpu()


HANDLERS = (("render_init", on_render_init), ("render_pre", on_render_pre),
            ("frame_change_post", on_layer_evaluated), ("render_complete", on_render_end),
            ("render_cancel", on_render_end), ("load_post", on_load_post))
