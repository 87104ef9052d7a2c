"""The GLSL ray marcher (glsl/, addon/render/glsl_backend.py) on Blender's GPU module, headless on Mesa's
software OpenGL, against the CPU renderer on real trained assets: DVR and iso, shading, empty-
space skipping on and off, perspective and orthographic views, a sequence between keyframes,
every activation, weights in a uniform buffer and in a texture; the overlay's drawing of a
marched frame; the "gpu" device in the backend registry.

Why 40 dB: the marcher runs the network in float32 like the CPU but sets rays up in float32 (the
CPU in float64) and its sin/cos are the GPU's, so a sample near a threshold (the DVR depth
threshold, the iso value) can be taken a step earlier or later; elsewhere the images agree to
~1e-4.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from support.blender import MODULE, bpy, core_module, data_file
from support.colour import srgb
from support.requirements import require_module

pytestmark = pytest.mark.blender


def addon_module(name):
    return sys.modules[f"{MODULE}.addon.{name}"]


_ASSETS: dict = {}


def trained(channels=32, layers=3, activation="snakealt"):
    """A fuel asset trained for a fixed number of epochs with this network (cached)."""
    require_module("torch")
    key = (channels, layers, activation)
    if key not in _ASSETS:
        from neuvol.core import CompressSettings, compress
        from neuvol.core.model.config import NetworkConfig
        from neuvol.core.volume.files import read_volume

        volume = read_volume(data_file("fuel_64x33x32_uint8.raw"))
        net = NetworkConfig(channels=channels, hidden_layers=layers, activation=activation)
        budget = 40_000 if channels * layers <= 128 else 120_000
        result = compress(volume, CompressSettings(max_bytes=budget, network=net, epochs=8, threads=2, seed=1))
        _ASSETS[key] = core_module("asset.format").load_asset_bytes(result.asset.to_bytes())
    return _ASSETS[key]


@pytest.fixture(scope="module")
def plume():
    require_module("torch")
    from neuvol.core import CompressSettings, compress_sequence
    from neuvol.core.volume.sequence import read_sequence

    pattern = data_file("fuel_64x33x32_uint8.raw").parents[1] / "sequences" / "smoke_plume" / "raw"
    seq = read_sequence(pattern / "smoke_####_64x96x64_float32.raw", frames=[19, 29])
    asset = compress_sequence(seq, CompressSettings(ratio=20, epochs=6, threads=2, keyframe_every=1, seed=1)).asset
    return core_module("asset.format").load_asset_bytes(asset.to_bytes())


def camera(asset, width=64, height=48, orthographic=False):
    cli_render = core_module("cli.render")
    centre, radius = cli_render.box_centre_and_radius(asset.normalised_to_world())
    return core_module("render.camera").Camera.orbit(30.0, 20.0, 3.0 * radius, 40.0, width, height, target=centre,
                                              orthographic=orthographic, ortho_scale=2.2 * radius)


def compare(gpu_ready, asset, time=None, orthographic=False, tf="fire", **settings):
    render = core_module("render.cpu_renderer")
    glsl_renderer = addon_module("render.glsl_backend").GlslRenderer(asset)
    cam = camera(asset, orthographic=orthographic)
    tf = core_module("render.transfer").resolve_tf(tf)
    box = asset.normalised_to_world()
    s = render.RenderSettings(**settings)
    gpu = glsl_renderer.render(cam, tf, s, box, time)
    ref = render.render(core_module("evaluation.evaluator").AssetField(asset, time), cam, tf, s, box)
    assert ref.rgba[..., 3].max() > 0.3, "the view must show the volume"
    quality = core_module("render.image_metrics").psnr(ref.rgba, gpu.rgba)
    assert quality >= 40.0, f"{settings}: {quality:.1f} dB"
    # The same pixels reach the depth threshold, at about the same depth (a step either way).
    assert (np.isinf(ref.depth) != np.isinf(gpu.depth)).mean() <= 0.01
    both = np.isfinite(ref.depth) & np.isfinite(gpu.depth)
    step = s.step * float(np.linalg.norm(box[:3, :3], axis=0).max()) / min(asset.dims)
    assert np.median(np.abs(gpu.depth[both] - ref.depth[both])) <= step
    return gpu, ref


@pytest.mark.parametrize("settings", [
    dict(),
    dict(shading=True),
    dict(empty_space_skipping=False),
    dict(mode="iso", iso_value=0.3),
    dict(mode="iso", iso_value=0.3, iso_refine_steps=0),
    dict(step=1.3, opacity_scale=2.0, early_termination=0.9),
], ids=["dvr", "shaded", "no-skipping", "iso", "iso-unrefined", "coarse-steps"])
def test_glsl_matches_the_cpu_renderer(gpu_ready, settings):
    compare(gpu_ready, trained(), **settings)


def test_orthographic_views(gpu_ready):
    compare(gpu_ready, trained(), orthographic=True, shading=True)


@pytest.mark.parametrize("activation", ["snake", "sine", "relu"])
def test_every_activation(gpu_ready, activation):
    compare(gpu_ready, trained(16, 2, activation))  # small: each shape is a shader to compile


def test_weights_past_a_uniform_buffer_go_into_a_texture(gpu_ready):
    asset = trained(48, 3)  # 48x3 holds ~9k floats, past 16 KiB
    assert not core_module("backends.glsl").variant_for(asset.config, "dvr", False).weights_in_ubo
    compare(gpu_ready, asset)


def test_a_sequence_between_keyframes(gpu_ready, plume):
    for time in (19.0, 23.5):
        compare(gpu_ready, plume, time=time, tf="smoke", opacity_scale=4.0)


def test_frames_larger_than_a_tile_are_marched_in_tiles(gpu_ready, monkeypatch):
    gpu_render = addon_module("render.glsl_backend")
    asset = trained()
    cam = camera(asset, 50, 30)
    tf = core_module("render.transfer").resolve_tf("fire")
    whole = gpu_render.GlslRenderer(asset).render(cam, tf)
    monkeypatch.setattr(gpu_render, "TILE", 16)
    tiled = gpu_render.GlslRenderer(asset).render(cam, tf)
    np.testing.assert_array_equal(whole.rgba, tiled.rgba)
    np.testing.assert_array_equal(whole.depth, tiled.depth)


def test_the_overlay_draws_a_marched_frame_like_the_cpu_preview(gpu_ready):
    """The viewport path: march into textures, draw them with the preview shader into a
    framebuffer (no read-back in between), compare with the CPU image of the same camera."""
    gpu = gpu_ready
    overlay = addon_module("render.viewport")
    asset = trained()
    cam = camera(asset)
    tf = core_module("render.transfer").resolve_tf("fire")
    marched = addon_module("render.glsl_backend").GlslRenderer(asset).march(cam, tf, None, asset.normalised_to_world())
    offscreen = gpu.types.GPUOffScreen(cam.width, cam.height, format="RGBA32F")
    with offscreen.bind():
        fb = gpu.state.active_framebuffer_get()
        fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
        display = addon_module("render.display")
        overlay.draw_preview(None, None, cam.projection_matrix, display.DisplaySettings("sRGB"), display.standard(),
                             (marched.rgba, marched.window_depth))
        buf = fb.read_color(0, 0, cam.width, cam.height, 4, 0, "FLOAT")
    offscreen.free()
    buf.dimensions = cam.width * cam.height * 4
    drawn = np.array(buf, dtype=np.float32).reshape(cam.height, cam.width, 4)[::-1]
    render = core_module("render.cpu_renderer")
    ref = render.render(core_module("evaluation.evaluator").AssetField(asset), cam, tf, render.RenderSettings(),
                        asset.normalised_to_world())
    assert core_module("render.image_metrics").psnr(srgb(ref.rgba), drawn) >= 40.0  # as Standard shows it


def _read_rgba(marched, cam) -> np.ndarray:
    buf = marched.rgba.read()
    buf.dimensions = cam.width * cam.height * 4
    return np.array(buf, dtype=np.float32).reshape(cam.height, cam.width, 4)


def test_one_shader_per_network_variant_and_frames_reuse_their_textures(gpu_ready):
    """A training snapshot, a retrain or another object of the same network shape compiles
    nothing; a view's next frame goes into its textures, another view's into its own."""
    glsl_backend = addon_module("render.glsl_backend")
    asset = trained()
    snapshot = core_module("asset.format").load_asset_bytes(asset.to_bytes())  # a new Asset object, same shape
    tf = core_module("render.transfer").resolve_tf("fire")
    box, near, far = asset.normalised_to_world(), camera(asset), camera(asset)
    far.view_matrix = far.view_matrix.copy()
    far.view_matrix[2, 3] -= 0.5  # the camera moved back a little
    first = glsl_backend.GlslRenderer(asset)
    first_frame = first.march(near, tf, None, box, slot="view A")
    compiled = glsl_backend.compiles[0]
    second = glsl_backend.GlslRenderer(snapshot)
    second.march(near, tf, None, box, slot="view A")
    assert glsl_backend.compiles[0] == compiled  # the shader of that variant was reused
    shown = _read_rgba(first_frame, near).copy()
    moved = first.march(far, tf, None, box, slot="view A")
    assert moved.rgba is first_frame.rgba  # updated in place
    other = first.march(near, tf, None, box, slot="view B")
    assert other.rgba is not moved.rgba
    np.testing.assert_array_equal(_read_rgba(other, near), shown)  # view B: its own frame
    assert np.abs(_read_rgba(moved, far) - shown).max() > 0.05  # view A still shows its moved frame


def test_gpu_is_a_device_auto_skips_on_a_software_rasteriser(gpu_ready):
    backends = core_module("backends")
    assert "gpu" in backends.devices()
    ok, why = backends._REGISTRY["gpu"].status()
    assert ok, why
    notices = []
    asset = trained()
    renderer = backends.AssetRenderer(asset, "auto", notices.append)
    if "llvmpipe" in gpu_ready.platform.renderer_get().lower():
        assert renderer.backend == "cpu" and "software rasteriser" in notices[0]
    named = backends.AssetRenderer(asset, "gpu", notices.append)
    assert named.backend == "gpu" and named.main_thread
    assert backends.PointSampler(asset, "gpu", notices.append).backend == "cpu"
    assert notices[-1] == "evaluating on the CPU (gpu renders only)"


def test_render_neural_volume_on_the_gpu_device(gpu_ready, blank, fuel_asset):
    """The operator with Render Device GPU: rendered on the main thread, the same image as the
    CPU's into the same Image, and the report says which device rendered."""
    from mathutils import Vector

    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    obj.neuvol.density_scale = 3.0
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    blank.scene.collection.objects.link(cam)
    cam.location = Vector(obj.location) + Vector((0.0, -6.0, 1.0))
    cam.rotation_euler = (Vector(obj.location) - cam.location).to_track_quat("-Z", "Y").to_euler()
    blank.scene.camera = cam
    blank.scene.render.resolution_x, blank.scene.render.resolution_y = 48, 36
    blank.scene.render.resolution_percentage = 100
    prefs = addon_module("package").preferences()
    images = {}
    try:
        for device in ("cpu", "gpu"):
            prefs.render_device = device
            addon_module("render.renderer_cache").clear()
            assert bpy.ops.neuvol.render() == {"FINISHED"}
            pixels = np.empty(48 * 36 * 4, dtype=np.float32)
            bpy.data.images["Neural Volume Render"].pixels.foreach_get(pixels)
            images[device] = pixels.reshape(36, 48, 4)
            asset = addon_module("scene.storage").load_object_asset(obj)
            assert addon_module("render.renderer_cache").asset_renderer(asset, "render").backend == device
    finally:
        prefs.render_device = "auto"
        addon_module("render.renderer_cache").clear()
    assert images["cpu"][..., 3].max() > 0.1
    assert core_module("render.image_metrics").psnr(images["cpu"], images["gpu"]) >= 40.0
