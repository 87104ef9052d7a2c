"""Neural volumes in Blender's own renders (addon/render/final.py, addon/render/compositing.py,
addon/render/native_volume.py): every frame of an animation, stills from a fresh process as a farm node runs
them, meshes in front and behind, border and crop, the view layer rule, the compositor left as
it was, and the just-in-time native volume against Beer-Lambert.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from support.blender import MODULE, bpy, core_module, data_file, emitter, require_openvdb
from support.requirements import require_module
from support.scenes import H, W, cycles, farm_render, fuel_in_front_of_a_camera, rendered

pytestmark = pytest.mark.blender


def addon_module(name):
    return sys.modules[f"{MODULE}.addon.{name}"]


@pytest.fixture(scope="module")
def plume(tmp_path_factory) -> Path:
    """A sequence asset of the real smoke plume's frames 19 and 29 (both keyframes)."""
    require_module("torch")
    from neuvol.core.asset.format import save_asset
    from neuvol.core import CompressSettings, compress_sequence
    from neuvol.core.volume.sequence import read_sequence

    pattern = data_file("fuel_64x33x32_uint8.raw").parents[1] / "sequences" / "smoke_plume" / "raw"
    seq = read_sequence(pattern / "smoke_####_64x96x64_float32.raw", frames=[19, 29])
    asset = compress_sequence(seq, CompressSettings(ratio=20, epochs=6, threads=2, keyframe_every=1, seed=1)).asset
    path = tmp_path_factory.mktemp("plume") / "plume.nvol"
    save_asset(asset, path)
    return path


def set_up_shot(context, asset_path, density=4.0):
    """The asset's object where its box maps, a camera looking at it (moving over frames 19-29)."""
    from mathutils import Vector

    assert bpy.ops.neuvol.import_volume(filepath=str(asset_path)) == {"FINISHED"}
    obj = context.active_object
    obj.neuvol.density_scale = density
    centre = Vector(obj.matrix_world.translation)
    radius = max(obj.scale)  # the Empty's cube is [-1, 1] scaled
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    context.scene.collection.objects.link(cam)
    context.scene.camera = cam
    for frame, dx in ((19, -0.6), (29, 0.6)):
        cam.location = centre + Vector((dx * radius, -4.0 * radius, 0.8 * radius))
        cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    cycles(context.scene, transparent=False)
    return obj, cam


def cli_render(tmp_path, asset_path, obj, cam, frame, tag) -> np.ndarray:
    """`neuvol render --time` of the same camera at `frame` (its matrices written to a JSON file)."""
    scene = bpy.context.scene
    scene.frame_set(frame)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    view = cam.matrix_world.normalized().inverted()
    proj = cam.calc_matrix_camera(depsgraph, x=W, y=H, scale_x=1.0, scale_y=1.0)
    camera_file = tmp_path / f"camera_{tag}.json"
    camera_file.write_text(json.dumps({"view_matrix": [list(r) for r in view],
                                       "projection_matrix": [list(r) for r in proj]}))
    tf_file = tmp_path / f"tf_{tag}.json"
    core_module("render.transfer").save_tf(tf_file, addon_module("render.inputs").transfer_function(obj))
    out = tmp_path / f"cli_{tag}.exr"
    args = ["render", str(asset_path), "-o", str(out), "--camera", str(camera_file), "--width", str(W),
            "--height", str(H), "--tf", str(tf_file), "--time", str(float(frame)), "--device", "cpu"]
    assert core_module("cli.commands").main(args) == 0
    return core_module("render.image_files").load_exr(out)[0]


def volume_psnr(neural, test, reference=None) -> float:
    """PSNR of `test` against `reference` (default: the neural render) over the pixels the
    neural render covers."""
    reference = neural if reference is None else reference
    mask = neural[..., 3] > 1e-3
    assert mask.mean() > 0.05, "the view must show the volume"
    return core_module("render.image_metrics").psnr(reference[mask][None], test[mask][None])


def test_an_animation_shows_every_frame_of_the_sequence(blank, plume, tmp_path):
    obj, cam = set_up_shot(blank, plume)
    scene = blank.scene
    c, r = obj.matrix_world.translation, max(obj.scale)
    back = (0.2, 0.3, 0.4)
    emitter("Backdrop", [(c.x - 50 * r, c.y + 3 * r, c.z - 50 * r), (c.x + 50 * r, c.y + 3 * r, c.z - 50 * r),
                         (c.x + 50 * r, c.y + 3 * r, c.z + 50 * r), (c.x - 50 * r, c.y + 3 * r, c.z + 50 * r)], back)
    scene.frame_start, scene.frame_end, scene.frame_step = 19, 29, 5
    scene.render.filepath = str(tmp_path / "anim_####")
    compositing = addon_module("render.compositing")
    before = compositing.snapshot(scene)
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    frames = {f: rendered(tmp_path / f"anim_{f:04d}.exr") for f in (19, 24, 29)}
    for f, got in frames.items():
        neural = cli_render(tmp_path, plume, obj, cam, f, str(f))
        want = neural + (1.0 - neural[..., 3:]) * np.array([*back, 1.0], dtype=np.float32)  # over the backdrop
        assert volume_psnr(neural, got, want) >= 35.0, f"frame {f}"
        empty = neural[..., 3] == 0
        np.testing.assert_allclose(got[empty], np.broadcast_to([*back, 1.0], got[empty].shape), atol=2e-3)
    assert np.abs(frames[19] - frames[24]).max() > 0.05 and np.abs(frames[24] - frames[29]).max() > 0.05
    # Afterwards the scene is as it was: the compositor (off here) and Z pass as before, no images left.
    assert compositing.snapshot(scene) == before and not compositing.is_on(scene)
    assert not scene.view_layers[0].use_pass_z
    assert not any(i.name.startswith(compositing.PREFIX) for i in bpy.data.images)
    assert not any(key[0] == "final" for key in addon_module("render.renderer_cache")._renderers)  # memory freed


@pytest.mark.parametrize("engine", ["CYCLES", "EEVEE"])
def test_meshes_in_front_hide_the_volume_and_behind_show_through(blank, fuel_asset, tmp_path, engine):
    from mathutils import Vector

    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    obj.location = (0.0, 0.0, 0.0)
    obj.scale = (1.0, 0.6, 0.5)
    obj.neuvol.density_scale = 3.0
    scene = blank.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.location = (0.0, -6.0, 0.0)
    cam.rotation_euler = (Vector((0, 0, 0)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    cycles(scene)
    if engine == "EEVEE":
        scene.render.engine = addon_module("compat").eevee_engine()
    scene.render.filepath = str(tmp_path / "alone.exr")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    alone = rendered(tmp_path / "alone.exr")
    assert alone[..., 3].max() > 0.3

    back, front = (0.2, 0.3, 0.4), (0.9, 0.1, 0.1)
    emitter("Backdrop", [(-50, 4, -50), (50, 4, -50), (50, 4, 50), (-50, 4, 50)], back)
    emitter("Front", [(-5, -2, -5), (0, -2, -5), (0, -2, 5), (-5, -2, 5)], front)  # the left half, in front
    scene.render.film_transparent = False
    scene.render.filepath = str(tmp_path / "mixed.exr")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    got = rendered(tmp_path / "mixed.exr")
    left, right = slice(0, W // 2 - 2), slice(W // 2 + 2, W)
    np.testing.assert_allclose(got[:, left, :3], np.broadcast_to(front, got[:, left, :3].shape), atol=2e-3)
    want = alone[:, right] + (1.0 - alone[:, right, 3:]) * np.array([*back, 1.0], dtype=np.float32)
    np.testing.assert_allclose(got[:, right], want, atol=3e-3)
    assert alone[:, left, 3].max() > 0.3  # the front quad did hide some volume


def test_a_farm_node_renders_frame_n_from_the_saved_file(blank, plume, tmp_path):
    """`blender -b scene.blend -f 24` as a fresh process does it: the extension enabled from the
    user's extensions, the file opened, the frame set, a still written."""
    obj, cam = set_up_shot(blank, plume)
    blank.scene.render.film_transparent = True
    blend = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "farm_0024.exr"
    run = farm_render(blend, out, frame=24)
    assert run.returncode == 0 and out.is_file(), run.stderr[-2000:]
    want = cli_render(tmp_path, plume, obj, cam, 24, "farm")
    assert volume_psnr(want, rendered(out)) >= 35.0


def test_border_and_crop_render_their_part(blank, fuel_asset, tmp_path):
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    scene.render.resolution_percentage = 50
    scene.render.resolution_x, scene.render.resolution_y = 2 * W, 2 * H
    scene.render.filepath = str(tmp_path / "full.exr")
    bpy.ops.render.render(write_still=True)
    full = rendered(tmp_path / "full.exr")
    assert full.shape[:2] == (H, W) and full[..., 3].max() > 0.3
    r = scene.render
    r.use_border, r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = True, 0.25, 0.75, 0.5, 1.0
    for crop in (False, True):
        r.use_crop_to_border = crop
        r.filepath = str(tmp_path / f"border_{crop}.exr")
        bpy.ops.render.render(write_still=True)
        got = rendered(tmp_path / f"border_{crop}.exr")
        x0, x1, top = int(0.25 * W), int(0.75 * W), H - int(1.0 * H)
        part = full[top:top + H // 2, x0:x1]
        if crop:
            assert got.shape[:2] == part.shape[:2]
            np.testing.assert_allclose(got, part, atol=1e-4)
        else:
            np.testing.assert_allclose(got[top:top + H // 2, x0:x1], part, atol=1e-4)
            assert got[H // 2:, :, 3].max() == 0.0  # outside the border: nothing


def test_only_what_the_view_layer_renders_is_composited(blank, fuel_asset, tmp_path):
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    selection = addon_module("render.selection")
    layer = scene.view_layers[0]
    assert selection.renders_in(obj, layer)

    def alpha() -> float:
        scene.render.filepath = str(tmp_path / "vl.exr")
        bpy.ops.render.render(write_still=True)
        return float(rendered(tmp_path / "vl.exr")[..., 3].max())

    assert alpha() > 0.3
    obj.hide_render = True
    assert not selection.renders_in(obj, layer) and alpha() == 0.0
    obj.hide_render = False
    shelf = bpy.data.collections.new("Shelf")
    scene.collection.children.link(shelf)
    for c in list(obj.users_collection):
        c.objects.unlink(obj)
    shelf.objects.link(obj)
    assert selection.renders_in(obj, layer)
    layer.layer_collection.children["Shelf"].exclude = True
    assert not selection.renders_in(obj, layer) and alpha() == 0.0
    layer.layer_collection.children["Shelf"].exclude = False
    assert alpha() > 0.3


def uniform_asset(tmp_path) -> Path:
    """A 24^3 box of density 1 inside a one-voxel border of 0 (so the normalised range is 0..1)."""
    require_module("torch")
    from neuvol.core.asset.format import save_asset
    from neuvol.core import CompressSettings, compress
    from neuvol.core.volume.volume import Volume

    data = np.zeros((24, 24, 24), np.float32)
    data[1:-1, 1:-1, 1:-1] = 1.0
    result = compress(Volume(data), CompressSettings(ratio=4, epochs=20, threads=2, seed=0))
    path = tmp_path / "uniform.nvol"
    save_asset(result.asset, path)
    return path


def looking_down_at(obj, scene):
    """The scene's camera: orthographic, 0.5 wide, 2 above the object, looking down -z."""
    data = bpy.data.cameras.new("Camera")
    data.type, data.ortho_scale = "ORTHO", 0.5
    cam = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.location = (*obj.matrix_world.translation.xy, obj.matrix_world.translation.z + 2.0)
    return cam

def test_a_native_volume_renders_through_a_collection_instance(blank, tmp_path):
    """Final Render Native inside a collection that only an instance shows (the collection itself
    excluded from the view layer): its frame is decoded and the engine renders it where the
    instance puts it, as much of it as where the object itself stands."""
    require_openvdb()
    assert bpy.ops.neuvol.import_volume(filepath=str(uniform_asset(tmp_path))) == {"FINISHED"}
    obj = blank.active_object
    obj.scale = (0.25, 0.25, 0.25)
    obj.neuvol.density_scale = 0.05
    scene = blank.scene
    smoke = bpy.data.collections.new("Smoke")
    scene.collection.children.link(smoke)
    for collection in list(obj.users_collection):
        collection.objects.unlink(obj)
    smoke.objects.link(obj)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "instanced.blend"))
    obj.neuvol.final_render = "native"
    assert smoke in obj.neuvol.decoded.users_collection  # beside its Empty: instanced with it
    cam = looking_down_at(obj, scene)
    cycles(scene)
    scene.cycles.samples = 16
    scene.render.resolution_x = scene.render.resolution_y = 16

    def centre_alpha(name):
        scene.render.filepath = str(tmp_path / f"{name}.exr")
        assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
        return rendered(tmp_path / f"{name}.exr")[4:12, 4:12, 3].mean()

    direct = centre_alpha("direct")
    instancer = bpy.data.objects.new("Smoke instance", None)
    instancer.instance_type, instancer.instance_collection = "COLLECTION", smoke
    instancer.location = (10.0, 0.0, 0.0)
    scene.collection.objects.link(instancer)
    blank.view_layer.layer_collection.children["Smoke"].exclude = True
    assert addon_module("render.native_volume").show_frames(scene, render=True) == 1  # found through the instance
    cam.location.x += 10.0
    through_instance = centre_alpha("instanced")
    assert direct > 0.05 and abs(through_instance - direct) <= 0.03, (direct, through_instance)


def test_native_volumes_are_decoded_per_frame_and_match_beer_lambert(blank, tmp_path):
    require_openvdb()
    asset_path = uniform_asset(tmp_path)
    assert bpy.ops.neuvol.import_volume(filepath=str(asset_path)) == {"FINISHED"}
    obj = blank.active_object
    obj.scale = (0.25, 0.25, 0.25)  # the object's scale must not change the optical depth
    density = 0.05
    obj.neuvol.density_scale = density
    scene = blank.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "native.blend"))
    obj.neuvol.final_render = "native"
    decoded = obj.neuvol.decoded
    assert decoded is not None and decoded.type == "VOLUME" and not decoded.hide_render
    assert scene.world is not None  # Blender 5.0 renders VDB volumes invisible without one
    looking_down_at(obj, scene)
    cycles(scene)
    scene.cycles.samples = 64
    scene.render.resolution_x = scene.render.resolution_y = 16
    scene.render.filepath = str(tmp_path / "native.exr")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    alpha = rendered(tmp_path / "native.exr")[4:12, 4:12, 3].mean()
    # Beer-Lambert through the decoded grid along z, in asset voxels (the file is what Cycles reads).
    path = Path(bpy.path.abspath(decoded.data.filepath))
    assert path.parent.name == "native" and path.parent.parent.name == "neuvol_cache"
    grid = core_module("volume.files").read_volume(str(path))
    column = grid.data[:, 6:18, 6:18].astype(np.float64)  # (z, y, x): the centre half, as the pixels
    depth = density * column.sum(axis=0) * (24 / grid.dims[2])
    want = float((1.0 - np.exp(-depth)).mean())
    assert abs(alpha - want) <= 0.05, (alpha, want)
    # The same frame again reuses the file; the cache stays under its bound.
    stamp = path.stat().st_mtime_ns
    assert addon_module("render.native_volume").show_frames(scene, render=False) == 1
    assert path.stat().st_mtime_ns >= stamp and len(list(path.parent.glob("*.vdb"))) == 1


def test_the_native_cache_keeps_under_its_bound(tmp_path):
    trim = addon_module("render.native_volume").trim
    import os
    import time

    for i in range(6):
        f = tmp_path / f"f{i}.vdb"
        f.write_bytes(b"x" * 1000)
        os.utime(f, (time.time() - 100 + i, time.time() - 100 + i))
    keep = tmp_path / "f0.vdb"
    mine = {tmp_path / f"f{i}.vdb" for i in range(6)}
    assert trim(tmp_path, 2500, {keep}, mine) == 4
    assert sorted(p.name for p in tmp_path.glob("*.vdb")) == ["f0.vdb", "f5.vdb"]
    # Another process's frames (a farm node sharing the folder) are never deleted, however old.
    for i in range(6, 9):
        (tmp_path / f"f{i}.vdb").write_bytes(b"x" * 1000)
        os.utime(tmp_path / f"f{i}.vdb", (time.time() - 1000, time.time() - 1000))
    assert trim(tmp_path, 0, {keep}, mine) == 1
    assert sorted(p.name for p in tmp_path.glob("*.vdb")) == ["f0.vdb", "f6.vdb", "f7.vdb", "f8.vdb"]


def test_object_motion_and_frame_offset_are_honoured(blank, plume, tmp_path):
    """The object moves between keyframes and plays its sequence 10 frames early: each rendered
    frame shows it where it is and at the time it shows then, as the core renderer draws it."""
    obj, cam = set_up_shot(blank, plume)
    scene = blank.scene
    scene.render.film_transparent = True
    cam.animation_data_clear()
    obj[addon_module("scene.scene_time").OFFSET_KEY] = 10.0
    start = obj.location.copy()
    for frame, dx in ((9, 0.0), (19, 0.4 * max(obj.scale))):
        obj.location = start + type(start)((dx, 0.0, 0.0))
        obj.keyframe_insert("location", frame=frame)
    scene.frame_start, scene.frame_end, scene.frame_step = 9, 19, 10
    scene.render.filepath = str(tmp_path / "moving_####")
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    look, render, evaluator = addon_module("render.inputs"), core_module("render.cpu_renderer"), core_module("evaluation.evaluator")
    asset = addon_module("scene.storage").load_object_asset(obj)
    images = []
    for frame in (9, 19):
        scene.frame_set(frame)
        camera = look.scene_camera(scene, bpy.context.evaluated_depsgraph_get())
        time = addon_module("scene.scene_time").object_time(obj, scene)
        assert time == frame + 10
        want = render.render(evaluator.AssetField(asset, time), camera, look.transfer_function(obj),
                             look.render_settings(obj), look.object_box(obj)).rgba
        got = rendered(tmp_path / f"moving_{frame:04d}.exr")
        assert volume_psnr(want, got) >= 35.0, f"frame {frame}"
        images.append(got)
    assert np.abs(images[0] - images[1]).max() > 0.1
