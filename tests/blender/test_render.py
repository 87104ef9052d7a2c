"""Import an asset, store it (external and embedded) across save/reload, render it from the
scene camera into an Image and an EXR that match the core renderer."""
from __future__ import annotations

import importlib
import shutil

import numpy as np
import pytest

from support.blender import MODULE, bpy

pytestmark = pytest.mark.blender


def addon_module(name):
    return importlib.import_module(f"{MODULE}.addon.{name}")


def import_asset(path):
    assert bpy.ops.neuvol.import_volume(filepath=str(path)) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.neuvol.is_neural
    return obj


def add_camera(context, location=(0.0, -6.0, 1.0), target=(0.0, 0.0, 0.0), size=(40, 30)):
    from mathutils import Vector

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    context.scene.collection.objects.link(cam)
    cam.location = location
    cam.rotation_euler = (Vector(target) - Vector(location)).to_track_quat("-Z", "Y").to_euler()
    context.scene.camera = cam
    context.scene.render.resolution_x, context.scene.render.resolution_y = size
    context.scene.render.resolution_percentage = 100
    return cam


def test_imported_asset_sits_where_its_box_maps(blank, fuel_asset):
    from neuvol.core.asset.format import load_asset

    asset = load_asset(fuel_asset)
    obj = import_asset(fuel_asset)
    box = addon_module("scene.placement").box_to_world(obj.matrix_world)
    np.testing.assert_allclose(box, asset.normalised_to_world(), atol=1e-4)
    assert tuple(obj.neuvol.source_dims) == (64, 33, 32)
    assert obj.neuvol.asset_bytes == fuel_asset.stat().st_size and obj.neuvol.psnr_db > 0
    assert obj.empty_display_type == "CUBE" and obj.neuvol.transfer_function.use_color_ramp


def test_render_to_image_and_exr_matches_the_core_renderer(blank, fuel_asset, tmp_path):
    from neuvol.core.asset.format import load_asset
    from neuvol.core.render.camera import Camera
    from neuvol.core.evaluation.evaluator import AssetField
    from neuvol.core.render.image_files import load_exr
    from neuvol.core.render.cpu_renderer import RenderSettings, render
    from neuvol.core.render.transfer import TransferFunction

    obj = import_asset(fuel_asset)
    # Make the box about 2 units wide at the origin so the camera frames it.
    obj.matrix_world = obj.matrix_world.Scale(1.0, 4) @ obj.matrix_world
    obj.scale = (1.0, 0.6, 0.5)
    obj.location = (0.0, 0.0, 0.0)
    obj.neuvol.density_scale = 3.0
    ramp = obj.neuvol.transfer_function.color_ramp
    ramp.elements[1].color = (1.0, 0.6, 0.2, 0.9)
    cam = add_camera(blank)
    exr = tmp_path / "nv.exr"
    assert bpy.ops.neuvol.render(filepath=str(exr)) == {"FINISHED"}

    image = bpy.data.images["Neural Volume Render"]
    assert tuple(image.size) == (40, 30) and image.is_float
    pixels = np.empty(40 * 30 * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    got = pixels.reshape(30, 40, 4)[::-1]  # Blender rows go bottom-up

    depsgraph = blank.evaluated_depsgraph_get()
    projection = np.array(cam.calc_matrix_camera(depsgraph, x=40, y=30))
    camera = Camera(np.array(cam.matrix_world.inverted()), projection, 40, 30)
    xs = (np.arange(256) + 0.5) / 256
    points = np.column_stack([xs] + [np.interp(xs, [0, 1], [0, c]) for c in (1.0, 0.6, 0.2, 0.9)])
    box = np.array(obj.matrix_world) @ np.array([[2, 0, 0, -1], [0, 2, 0, -1], [0, 0, 2, -1], [0, 0, 0, 1.0]])
    want = render(AssetField(load_asset(fuel_asset)), camera, TransferFunction(points, opacity_scale=3.0),
                  RenderSettings(), box_to_world=box)

    assert want.rgba[..., 3].max() > 0.05, "the reference image should show the volume"
    assert (want.rgba[..., 3] == 0).any(), "the volume should not fill the frame"
    np.testing.assert_allclose(got, want.rgba, atol=2e-3)
    rgba, depth = load_exr(exr)
    np.testing.assert_allclose(rgba, want.rgba, atol=2e-3)
    hit = np.isfinite(want.depth)
    assert hit.any()
    np.testing.assert_array_equal(np.isfinite(depth), hit)
    np.testing.assert_allclose(depth[hit], want.depth[hit], rtol=1e-3)


def test_asset_survives_save_and_reload_external_and_embedded(blank, fuel_asset, tmp_path):
    storage = addon_module("scene.storage")
    package = addon_module("package")
    obj = import_asset(fuel_asset)
    name = obj.name
    # A freshly trained asset lives in the unsaved file's cache until the .blend is saved.
    cached = package.cache_dir("assets") / "trained.nvol"
    shutil.copy(fuel_asset, cached)
    obj.neuvol.asset_path = str(cached)
    obj.neuvol.embed = True
    assert storage.embedded_bytes(obj) == fuel_asset.read_bytes()

    blend = tmp_path / "scene" / "scene.blend"
    blend.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert obj.neuvol.asset_path == "//trained.nvol"
    assert (blend.parent / "trained.nvol").read_bytes() == fuel_asset.read_bytes()

    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    obj = bpy.data.objects[name]
    assert obj.neuvol.asset_path == "//trained.nvol" and storage.asset_file(obj).is_file()
    assert storage.embedded_bytes(obj) == fuel_asset.read_bytes()

    # A copy of the .blend elsewhere still finds the asset (the recorded absolute path) ...
    moved = tmp_path / "elsewhere.blend"
    shutil.copy(blend, moved)
    bpy.ops.wm.open_mainfile(filepath=str(moved))
    obj = bpy.data.objects[name]
    assert storage.asset_file(obj) == blend.parent / "trained.nvol"
    # ... and when the .blend travels alone, the embedded copy still decodes.
    (blend.parent / "trained.nvol").rename(tmp_path / "gone.nvol")
    assert not storage.asset_file(obj).exists()
    asset = storage.load_object_asset(obj)
    assert tuple(asset.dims) == (64, 33, 32)

    assert MODULE in bpy.context.preferences.addons, "loading files keeps the extension enabled"
    obj.neuvol.embed = False
    assert storage.embedded_bytes(obj) is None and not storage.has_asset(obj)


def test_operators_report_user_errors(blank, fuel_asset, tmp_path):
    with pytest.raises(RuntimeError, match="no such file"):
        bpy.ops.neuvol.import_volume(filepath=str(tmp_path / "missing.nvol"))
    bad = tmp_path / "broken.nvol"
    bad.write_bytes(b"not an asset")
    with pytest.raises(RuntimeError, match="broken.nvol"):
        bpy.ops.neuvol.import_volume(filepath=str(bad))
    import_asset(fuel_asset)
    with pytest.raises(RuntimeError, match="poll"):  # no scene camera
        bpy.ops.neuvol.render()


def test_render_neural_volume_stores_the_image_and_reuses_it(blank, fuel_asset):
    obj = import_asset(fuel_asset)
    obj.scale = (1.0, 0.6, 0.5)
    obj.location = (0.0, 0.0, 0.0)
    obj.neuvol.density_scale = 3.0
    add_camera(blank)
    assert bpy.ops.neuvol.render() == {"FINISHED"}
    image = bpy.data.images["Neural Volume Render"]
    assert bpy.ops.neuvol.render() == {"FINISHED"}
    assert bpy.data.images["Neural Volume Render"] == image and len(bpy.data.images) == 1
    pixels = np.empty(40 * 30 * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    neural = pixels.reshape(30, 40, 4)[::-1]
    assert 0.05 < neural[..., 3].max() and (neural[..., 3] == 0).any()
    assert image.is_float and image.alpha_mode == "PREMUL" and image.packed_file is not None


def test_render_device_preference_picks_the_backend(blank, fuel_asset, monkeypatch):
    """Auto without a GPU renders on the CPU; CUDA without one is a reported error, not a crash;
    the renderer (and so the uploaded asset) is reused between renders."""
    driver = importlib.import_module(f"{MODULE}.core.backends.cuda_driver")
    monkeypatch.setattr(driver, "cuda_status", lambda: (False, "no NVIDIA driver: libcuda.so not found"))
    renderers = addon_module("render.renderer_cache")
    renderers.clear()
    obj = import_asset(fuel_asset)
    add_camera(blank, size=(16, 12))
    prefs = addon_module("package").preferences()
    prefs.render_device = "auto"
    assert bpy.ops.neuvol.render() == {"FINISHED"}
    asset = addon_module("scene.storage").load_object_asset(obj)
    r = renderers.asset_renderer(asset, "render")
    assert r.backend == "cpu" and renderers.asset_renderer(asset, "render") is r
    prefs.render_device = "cuda"
    try:
        with pytest.raises(RuntimeError, match="cuda requested but not usable: no NVIDIA driver"):
            bpy.ops.neuvol.render()
    finally:
        prefs.render_device = "auto"
