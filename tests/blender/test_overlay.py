"""The viewport preview: its camera agrees with bpy_extras.view3d_utils, its progressive schedule
goes coarse to fine, and it draws into a real GPU framebuffer (after a Workbench render has
initialised the gpu module headless)."""
from __future__ import annotations

import sys
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from mathutils import Matrix, Vector

from support.blender import MODULE, bpy
from support.colour import delta_e, srgb

pytestmark = pytest.mark.blender


def addon_module(name):
    return sys.modules[f"{MODULE}.addon.{name}"]


def fake_view(perspective: bool, width=64, height=48):
    """A region and region_3d as view3d_utils reads them, from a camera data block's matrices."""
    cam = bpy.data.cameras.new("view")
    cam.type = "PERSP" if perspective else "ORTHO"
    cam.ortho_scale = 5.0
    obj = bpy.data.objects.new("view", cam)
    obj.location = (3.0, -5.0, 2.0)
    obj.rotation_euler = (Vector((0.2, 0.1, 0.3)) - obj.location).to_track_quat("-Z", "Y").to_euler()
    bpy.context.scene.collection.objects.link(obj)
    window = obj.calc_matrix_camera(bpy.context.evaluated_depsgraph_get(), x=width, y=height)
    view = obj.matrix_world.inverted()
    region = SimpleNamespace(width=width, height=height)
    rv3d = SimpleNamespace(view_matrix=view, window_matrix=window, perspective_matrix=window @ view,
                           is_perspective=perspective, view_perspective="PERSP" if perspective else "ORTHO",
                           view_distance=10.0)
    return region, rv3d


@pytest.mark.parametrize("perspective", [True, False])
def test_preview_rays_match_view3d_utils(blank, perspective):
    from bpy_extras import view3d_utils

    region, rv3d = fake_view(perspective)
    camera = addon_module("render.inputs").view_camera(region, rv3d)
    assert (camera.width, camera.height) == (64, 48)
    cols, rows = np.array([0, 17, 63, 31]), np.array([0, 40, 47, 23])
    origins, dirs, _ = camera.rays(cols, rows)
    for o, d, c, r in zip(origins, dirs, cols, rows):
        coord = (c + 0.5, region.height - (r + 0.5))  # region y grows upwards
        want_dir = view3d_utils.region_2d_to_vector_3d(region, rv3d, coord)
        np.testing.assert_allclose(d, np.array(want_dir), atol=1e-5)
        # view3d_utils' origin (eye or ortho plane) and ours (near plane) are on the same ray.
        back = view3d_utils.location_3d_to_region_2d(region, rv3d, Vector(o))
        np.testing.assert_allclose(np.array(back), coord, atol=1e-3)
    point = Vector((0.3, 0.2, 0.1))
    want = view3d_utils.location_3d_to_region_2d(region, rv3d, point)
    got = camera.project(np.array([point]))[0]
    np.testing.assert_allclose(got, (want.x, region.height - want.y), atol=1e-4)
    half = addon_module("render.inputs").view_camera(region, rv3d, scale=8)
    assert (half.width, half.height) == (8, 6)


def test_progressive_passes_go_coarse_to_fine_and_restart_on_change(addon):
    overlay = addon_module("render.viewport")
    started = []

    def make_job(scale):
        started.append(scale)
        return lambda keep_going: (np.full((1, 1, 4), 1.0 / scale, dtype=np.float32), np.ones((1, 1), np.float32))

    preview = overlay.Preview()
    for _ in range(10):
        preview.request(("view", 1), make_job)
        preview.thread.join(5)
    assert started == list(overlay.SCALES)
    assert preview.rgba[0, 0, 0] == 1.0 and preview.serial == len(overlay.SCALES)

    started.clear()
    preview.request(("view", 2), make_job)
    preview.thread.join(5)
    assert started == [overlay.SCALES[0]]


def test_a_changed_view_cancels_the_running_pass(addon):
    overlay = addon_module("render.viewport")
    gate = threading.Event()

    def slow(scale):
        def job(keep_going):
            gate.wait(5)
            return (np.zeros((1, 1, 4), np.float32), np.ones((1, 1), np.float32)) if keep_going() else None
        return job

    preview = overlay.Preview()
    preview.request(("a",), slow)
    first = preview.thread
    preview.request(("b",), slow)  # still busy: cancels, the next redraw starts the new pass
    gate.set()
    first.join(5)
    assert preview.rgba is None and preview.level == 0
    preview.request(("b",), slow)
    preview.thread.join(5)
    assert preview.rgba is not None and preview.level == 1


def _draw(gpu, overlay, rgba, depth, projection, scene_depth: float, colour=None, background=(0.0, 0.0, 0.0, 0.0)):
    """Draw the preview into an offscreen buffer whose depth already holds `scene_depth` (a mesh
    drawn there), under `colour` (DisplaySettings; None: Standard); the colour it ends up with."""
    display = addon_module("render.display")
    h, w = rgba.shape[:2]
    offscreen = gpu.types.GPUOffScreen(w, h, format="RGBA32F")
    with offscreen.bind():
        fb = gpu.state.active_framebuffer_get()
        fb.clear(color=background, depth=scene_depth)
        if colour is None:
            overlay.draw_preview(rgba, depth, projection, display.DisplaySettings("sRGB"), display.standard())
        else:
            overlay.draw_preview(rgba, depth, projection, colour, display.lut(colour))
        buf = fb.read_color(0, 0, w, h, 4, 0, "FLOAT")
    offscreen.free()
    buf.dimensions = w * h * 4
    return np.array(buf, dtype=np.float32).reshape(h, w, 4)[::-1]  # framebuffer rows go bottom-up


def test_preview_image_draws_into_a_framebuffer(gpu_ready):
    gpu = gpu_ready
    overlay = addon_module("render.viewport")
    h, w = 6, 8
    rgba = np.zeros((h, w, 4), dtype=np.float32)
    rgba[0, :, :] = (0.5, 0.25, 0.0, 0.5)  # top row: half-transparent orange, premultiplied
    rgba[h - 1, 0] = (0.0, 0.0, 1.0, 1.0)  # bottom-left pixel: opaque blue
    depth = np.full((h, w), 5.0, dtype=np.float32)
    drawn = _draw(gpu, overlay, rgba, depth, Matrix.Identity(4), scene_depth=1.0)  # nothing drawn yet: far plane
    np.testing.assert_allclose(drawn, srgb(rgba), atol=3e-3)


@pytest.mark.parametrize("writes_depth", [True, False], ids=["gl_FragDepth", "compared-in-the-shader"])
def test_preview_is_hidden_by_what_lies_in_front(gpu_ready, monkeypatch, writes_depth):
    """The preview is depth-tested: a mesh nearer than the volume hides it, one behind does not;
    pixels that never reached the depth threshold sit at the far plane. The same where the shader
    may not write gl_FragDepth (Metal in 4.2) and compares depths itself."""
    gpu = gpu_ready
    overlay = addon_module("render.viewport")
    monkeypatch.setattr(overlay, "writes_depth", lambda: writes_depth)
    near, far = 0.1, 100.0
    projection = Matrix(((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)),
                         (0, 0, -1, 0)))

    def window_depth(d):  # what a mesh at view depth d leaves in the depth buffer
        clip = projection @ Vector((0.0, 0.0, -d, 1.0))
        return clip.z / clip.w * 0.5 + 0.5

    rgba = np.full((4, 4, 4), 0.5, dtype=np.float32)
    depth = np.full((4, 4), 10.0, dtype=np.float32)
    depth[:, 2:] = np.inf  # thin volume: never reached the threshold
    behind = _draw(gpu, overlay, rgba, depth, projection, scene_depth=window_depth(20.0))
    shown = srgb(rgba)[0, 0]
    assert np.allclose(behind[:, :2], shown, atol=3e-3)  # the mesh is behind the volume: volume shows
    assert np.allclose(behind[:, 2:], 0.0, atol=1e-3)  # faint pixels stay behind the mesh
    in_front = _draw(gpu, overlay, rgba, depth, projection, scene_depth=window_depth(5.0))
    assert np.allclose(in_front, 0.0, atol=1e-3)  # a mesh in front hides the whole volume
    nothing = _draw(gpu, overlay, rgba, depth, projection, scene_depth=1.0)
    assert np.allclose(nothing, shown, atol=3e-3)


def test_previews_follow_everything_they_show_and_forget_hidden_views(blank, fuel_asset):
    overlay = addon_module("render.viewport")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    region, rv3d = fake_view(True)
    key = overlay.view_key(region, rv3d, addon_module("render.selection").direct(obj))
    obj.neuvol.transfer_function.color_ramp.elements[1].color = (1.0, 0.0, 0.0, 1.0)  # the ramp, not a property
    assert overlay.view_key(region, rv3d, addon_module("render.selection").direct(obj)) != key
    key = overlay.view_key(region, rv3d, addon_module("render.selection").direct(obj))
    import os

    stat = os.stat(fuel_asset)
    os.utime(fuel_asset, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # retrained: the file changed
    assert overlay.view_key(region, rv3d, addon_module("render.selection").direct(obj)) != key

    stale = overlay.Preview(drawn_at=0.0)
    fresh = overlay.Preview(drawn_at=100.0)
    overlay._previews.update({(1, 1): stale, (1, 2): fresh})
    overlay.prune(now=100.5)
    assert (1, 1) not in overlay._previews and (1, 2) in overlay._previews and stale.cancel.is_set()
    overlay._previews.clear()


def _pixel_projection(w, h):
    """Region pixel coordinates (0..w, 0..h) to clip space, as a POST_PIXEL handler has them."""
    return Matrix(((2.0 / w, 0, 0, -1), (0, 2.0 / h, 0, -1), (0, 0, 1, 0), (0, 0, 0, 1)))


def _display_pixels(bpy, image, scene, path) -> np.ndarray:
    """What Blender shows of `image` under the scene's colour management (sRGB display values)."""
    out = scene.render.image_settings
    out.file_format, out.color_mode, out.color_depth = "PNG", "RGB", "16"
    image.save_render(str(path), scene=scene)
    shown = bpy.data.images.load(str(path))
    shown.colorspace_settings.name = "Non-Color"
    w, h = shown.size
    pixels = np.empty(w * h * 4, dtype=np.float32)
    shown.pixels.foreach_get(pixels)
    bpy.data.images.remove(shown)
    return pixels.reshape(h, w, 4)[::-1, :, :3]


@pytest.mark.parametrize("view", ["Standard", "AgX"])
def test_the_preview_is_colour_managed_like_f12(gpu_ready, blank, fuel_asset, tmp_path, view):
    """The viewport preview of the scene camera's view against F12 of the same frame, both as the
    display shows them (view transform, exposure, gamma), over a black world: mean CIE76 ΔE < 2."""
    from support.scenes import fuel_in_front_of_a_camera

    gpu = gpu_ready
    viewport, display = addon_module("render.viewport"), addon_module("render.display")
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    scene.render.film_transparent = False
    scene.world = None  # a black background
    scene.view_settings.view_transform = view
    scene.view_settings.exposure, scene.view_settings.gamma = 0.7, 1.1
    assert bpy.ops.render.render() == {"FINISHED"}
    f12 = _display_pixels(bpy, bpy.data.images["Render Result"], scene, tmp_path / "f12.png")

    depsgraph = blank.evaluated_depsgraph_get()
    camera = addon_module("render.inputs").scene_camera(scene, depsgraph)
    region = SimpleNamespace(width=camera.width, height=camera.height)
    rv3d = SimpleNamespace(view_matrix=Matrix(camera.view_matrix.tolist()),
                           window_matrix=Matrix(camera.projection_matrix.tolist()))
    job = viewport.make_render_job(addon_module("render.selection").direct(obj), region, rv3d)(1)
    rgba, depth = job(lambda: True)
    colour = display.display_settings(scene)
    offscreen = gpu.types.GPUOffScreen(camera.width, camera.height, format="RGBA32F")
    with offscreen.bind():
        fb = gpu.state.active_framebuffer_get()
        fb.clear(color=(0.0, 0.0, 0.0, 1.0), depth=1.0)
        viewport.draw_preview(rgba, depth, rv3d.window_matrix, colour, display.lut(colour))
        buf = fb.read_color(0, 0, camera.width, camera.height, 4, 0, "FLOAT")
    offscreen.free()
    buf.dimensions = camera.width * camera.height * 4
    shown = np.array(buf, dtype=np.float32).reshape(camera.height, camera.width, 4)[::-1, :, :3]
    assert f12.mean() > 0.05  # the volume is in the picture
    volume = rgba[..., 3] > 0.01  # where the volume is (the rest is black in both)
    assert volume.mean() > 0.1
    error = delta_e(shown, f12)[volume]
    assert error.mean() < 2.0, (view, error.mean(), np.percentile(error, 99))
    assert delta_e(rgba[..., :3], f12)[volume].mean() > 4.0  # what the overlay drew before: the test can tell


def test_the_viewport_applies_the_settings_its_shading_does(blank):
    display = addon_module("render.display")
    scene = blank.scene
    scene.view_settings.view_transform, scene.view_settings.exposure = "AgX", 1.5
    shading = SimpleNamespace(type="SOLID", use_scene_lights=False, use_scene_world=False,
                              use_scene_lights_render=True, use_scene_world_render=True)
    shown = display.display_settings(scene, shading)
    assert (shown.view, shown.exposure) == ("Standard", 0.0)
    shading.type = "MATERIAL"  # lookdev without the scene's lights: view transform and look only
    shown = display.display_settings(scene, shading)
    assert (shown.view, shown.exposure) == ("AgX", 0.0)
    shading.type = "RENDERED"
    assert display.display_settings(scene, shading) == display.display_settings(scene)
    assert display.display_settings(scene).exposure == 1.5


def test_an_srgb_framebuffer_gets_what_a_float_one_shows(gpu_ready):
    """The 3D view's overlay buffer stores sRGB and encodes what it is given: the shader hands it
    linear values (Blender's `srgbTarget`), so the bytes stored are the display values."""
    gpu = gpu_ready
    overlay, display = addon_module("render.viewport"), addon_module("render.display")
    rgba = np.zeros((4, 8, 4), dtype=np.float32)
    rgba[..., 3] = 1.0
    rgba[..., :3] = np.linspace(0.0, 1.0, 32).reshape(4, 8, 1)
    depth = np.full((4, 8), 5.0, dtype=np.float32)
    want = _draw(gpu, overlay, rgba, depth, Matrix.Identity(4), scene_depth=1.0)[..., :3]
    target = gpu.types.GPUTexture((8, 4), format="SRGB8_A8")
    framebuffer = gpu.types.GPUFrameBuffer(color_slots=(target,))
    with framebuffer.bind():
        framebuffer.clear(color=(0.0, 0.0, 0.0, 0.0))
        overlay.draw_preview(rgba, depth, Matrix.Identity(4), display.DisplaySettings("sRGB"), display.standard())
    stored = target.read()
    stored.dimensions = 4 * 8 * 4
    got = np.array(stored, dtype=np.float32).reshape(4, 8, 4)[::-1, :, :3] / 255.0
    np.testing.assert_allclose(got, want, atol=2.5 / 255)
