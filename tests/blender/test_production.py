"""Neural volumes in scenes as artists build them (issue 28): instances, the artist's compositor,
several view layers, farms that receive only the .blend, failures that are loud, and the
render's own evaluation on the thread Blender runs it on."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from support.blender import MODULE, bpy, core_module, data_file, require_openvdb
from support.requirements import require_module
from support.scenes import farm_render, fuel_in_front_of_a_camera, render_still, rendered

pytestmark = pytest.mark.blender


def addon_module(name):
    return sys.modules[f"{MODULE}.addon.{name}"]


def _shelve(obj):
    """Move `obj` into a collection of its own that is not in the scene (as a linked or asset
    collection is), and return it."""
    shelf = bpy.data.collections.new("Shelf")
    for c in list(obj.users_collection):
        c.objects.unlink(obj)
    shelf.objects.link(obj)
    return shelf


def test_instances_render_as_the_object_does(blank, fuel_asset, tmp_path):
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    direct = render_still(scene, tmp_path / "direct.exr")
    assert direct[..., 3].max() > 0.3
    shelf = _shelve(obj)
    assert render_still(scene, tmp_path / "none.exr")[..., 3].max() == 0.0  # not in the scene: not rendered

    holder = bpy.data.objects.new("Holder", None)  # a collection instance (Link/Append of a collection)
    holder.instance_type, holder.instance_collection = "COLLECTION", shelf
    scene.collection.objects.link(holder)
    np.testing.assert_allclose(render_still(scene, tmp_path / "instance.exr"), direct, atol=2e-4)

    # The viewport walks the same placements: two instances, each with its own matrix.
    second = bpy.data.objects.new("Holder 2", None)
    second.instance_type, second.instance_collection = "COLLECTION", shelf
    second.location = (0.0, 0.0, 50.0)
    scene.collection.objects.link(second)
    blank.view_layer.update()
    selection = addon_module("render.selection")
    found = selection.placements(blank.view_layer.depsgraph, lambda o: selection.wanted(o, selection.NEURAL))
    assert len(found) == 2 and len({p.key for p in found}) == 2
    assert sorted(round(p.matrix_world[2, 3] - obj.matrix_world[2][3], 3) for p in found) == [0.0, 50.0]
    bpy.data.objects.remove(second)

    # Geometry Nodes: Object Info as an instance, on a mesh object.
    bpy.data.objects.remove(holder)
    tree = bpy.data.node_groups.new("Instance it", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    info, out = tree.nodes.new("GeometryNodeObjectInfo"), tree.nodes.new("NodeGroupOutput")
    info.transform_space = "RELATIVE"  # the instance where the object is
    info.inputs["Object"].default_value = obj
    info.inputs["As Instance"].default_value = True
    tree.links.new(info.outputs["Geometry"], out.inputs[0])
    host = bpy.data.objects.new("Host", bpy.data.meshes.new("Host"))
    host.modifiers.new("Instance", "NODES").node_group = tree
    scene.collection.objects.link(host)
    np.testing.assert_allclose(render_still(scene, tmp_path / "nodes.exr"), direct, atol=2e-4)


def _artist_compositor(scene, on: bool):
    """Render Layers -> Invert -> the output, as an artist's grade; switched on or off."""
    compat = addon_module("compat")
    if compat.COMPOSITOR_NODE_GROUP:
        tree = bpy.data.node_groups.new("Grade", "CompositorNodeTree")
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        scene.compositing_node_group = tree
        layers, output = tree.nodes.new("CompositorNodeRLayers"), tree.nodes.new("NodeGroupOutput")
        scene.render.use_compositing = on
    else:
        scene.use_nodes = True
        tree = scene.node_tree
        for node in list(tree.nodes):
            tree.nodes.remove(node)
        layers, output = tree.nodes.new("CompositorNodeRLayers"), tree.nodes.new("CompositorNodeComposite")
        scene.use_nodes = on
    invert = tree.nodes.new("CompositorNodeInvert")
    tree.links.new(layers.outputs["Image"], invert.inputs["Color"])
    tree.links.new(invert.outputs[0], output.inputs[0])
    return tree


def test_the_artists_compositor_stays_theirs(blank, fuel_asset, tmp_path):
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    scene.render.film_transparent = False
    plain = render_still(scene, tmp_path / "plain.exr")
    assert plain[..., 3].min() == 1.0 and np.ptp(plain[..., 0]) > 0.1
    compositing = addon_module("render.compositing")

    _artist_compositor(scene, on=False)
    before = compositing.snapshot(scene)
    off = render_still(scene, tmp_path / "off.exr")
    np.testing.assert_allclose(off, plain, atol=2e-4)  # switched off: the Invert never ran, the volume is there
    assert compositing.snapshot(scene) == before and not compositing.is_on(scene)

    if compositing.COMPOSITOR_NODE_GROUP:
        scene.render.use_compositing = True
    else:
        scene.use_nodes = True
    before = compositing.snapshot(scene)
    graded = render_still(scene, tmp_path / "graded.exr")
    # The volume joined the render before the artist's grade: the grade applies to it as well.
    np.testing.assert_allclose(graded[..., :3], 1.0 - plain[..., :3], atol=2e-3)
    assert compositing.snapshot(scene) == before


def test_one_evaluation_per_frame_whatever_the_view_layers(blank, fuel_asset, tmp_path):
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    for i in range(3):
        scene.view_layers.new(f"Layer {i}")
    calls: list = []

    def count(scene_, depsgraph=None):
        calls.append(depsgraph.mode if depsgraph is not None else None)

    bpy.app.handlers.frame_change_post.append(count)
    try:
        with_volume = render_still(scene, tmp_path / "with.exr")
        calls_with = list(calls)
        calls.clear()
        bpy.data.objects.remove(obj)
        render_still(scene, tmp_path / "without.exr")
    finally:
        bpy.app.handlers.frame_change_post.remove(count)
    assert with_volume[..., 3].max() > 0.3
    assert calls_with == calls  # the artist's handler fires as often as without the extension:
    assert calls.count("RENDER") == 4  # once per view layer, Blender's own evaluation


def test_a_render_threads_frame_change_writes_nothing(blank, fuel_asset):
    """An interactive render calls frame_change_post on its render thread with the render's
    depsgraph (handler order: render_init, render_pre, then per view layer frame_change_post);
    the viewport's frame follower must not touch data there."""
    require_openvdb()
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    obj.neuvol.final_render = "native"  # a frame change would decode and show a VDB
    assert obj.neuvol.decoded is not None
    path = obj.neuvol.decoded.data.filepath
    obj.neuvol.decoded.data.filepath = ""
    follower = addon_module("render.frame_sync")
    worker = threading.Thread(target=follower.on_frame_change, args=(scene,))
    worker.start()
    worker.join()
    assert obj.neuvol.decoded.data.filepath == ""  # nothing written from another thread
    follower.on_frame_change(scene)  # the main thread's own frame change does show the frame
    assert obj.neuvol.decoded.data.filepath == path


def test_a_blend_alone_renders_and_a_failure_is_loud(blank, fuel_asset, tmp_path):
    """A farm node: the .blend copied alone renders its embedded volume; a volume whose asset is
    gone is one stderr line naming it and its file, and the render fails (exit status 1) without
    writing the frame — unless the preference says to go on."""
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    external = tmp_path / "external.nvol"
    shutil.copy(fuel_asset, external)
    assert bpy.ops.neuvol.import_volume(filepath=str(external)) == {"FINISHED"}
    lost = blank.active_object
    lost.name = "Lost Smoke"
    lost.location.x += 100.0  # out of the camera's view: the frame looks the same with or without it
    obj.neuvol.embed = True
    studio, farm = tmp_path / "studio", tmp_path / "farm"
    studio.mkdir()
    farm.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(studio / "shot.blend"))
    shutil.copy(studio / "shot.blend", farm / "shot.blend")  # the .blend alone
    external.unlink()

    out = farm / "frame.exr"
    run = farm_render(farm / "shot.blend", out)
    assert run.returncode == 1 and not out.exists(), run.stderr[-2000:]
    errors = [line for line in run.stderr.splitlines() if line.startswith("neuvol: error:") and "Lost Smoke" in line]
    assert len(errors) == 1 and "external.nvol" in errors[0], run.stderr[-2000:]

    run = farm_render(farm / "shot.blend", out, preferences={"keep_rendering_on_errors": True})
    assert run.returncode == 0 and out.is_file(), run.stderr[-2000:]
    assert rendered(out)[..., 3].max() > 0.3  # the embedded volume came with the file


def test_a_farm_pack_holds_what_the_render_needs(blank, tmp_path):
    """Blender Asset Tracer (what Flamenco packs with) on a compressed scene: the embedded asset
    needs nothing, and the source cache of the original that no longer renders is not shipped."""
    require_openvdb()
    require_module("torch")
    require_module("blender_asset_tracer")  # in requirements.txt
    bat = [sys.executable, "-c", "import sys; from blender_asset_tracer.cli import cli_main; sys.exit(cli_main())"]
    assert bpy.ops.neuvol.import_volume(filepath=str(data_file("fuel_64x33x32_uint8.raw"))) == {"FINISHED"}
    obj = blank.active_object
    blend = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    original = obj.neuvol.original
    assert original is not None and original.data.filepath

    def packed(tag: str) -> list[str]:
        """The files `bat pack` ships for the saved .blend, besides the .blend and its pack-info."""
        bpy.ops.wm.save_mainfile()
        target = tmp_path / f"pack_{tag}"
        run = subprocess.run([*bat, "pack", str(blend), str(target)], capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr[-2000:]
        return sorted(str(p.relative_to(target)) for p in target.rglob("*")
                      if p.is_file() and p.name not in ("shot.blend", "pack-info.txt"))

    assert any(name.endswith(".vdb") for name in packed("before"))  # before: the original's cache
    assert bpy.ops.neuvol.compress(ratio=4, epochs=1, device="cpu") == {"FINISHED"}
    assert obj.neuvol.embed
    assert packed("after") == []  # after: the asset is in the .blend, the original lets go of its file


def test_embedding_again_keeps_every_byte(blank, fuel_asset):
    """Retraining re-embeds over the old copy; Blender copies bytes assigned to an existing bytes
    ID property only up to the first NUL, so the old copy must go first."""
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    storage = addon_module("scene.storage")
    data = fuel_asset.read_bytes()
    assert b"\0" in data
    for _ in range(2):
        storage.set_embedded(obj, data)
        assert storage.embedded_bytes(obj) == data


def test_duplicates_and_renames_of_native_volumes(blank, fuel_asset):
    """Shift+D copies the decoded-object pointer: the duplicate gets a decoded object of its own;
    a rename neither decodes again nor adds a material."""
    require_openvdb()
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    obj.neuvol.final_render = "native"
    decoded = obj.neuvol.decoded
    assert decoded is not None and decoded.parent == obj
    native = addon_module("render.native_volume")
    frame, materials = decoded.data.filepath, len(bpy.data.materials)

    obj.name = "Renamed Smoke"
    assert native.show_frames(scene, render=False) == 1
    assert obj.neuvol.decoded == decoded and decoded.data.filepath == frame  # the same file: no new decode
    assert len(bpy.data.materials) == materials

    copy = obj.copy()  # what Shift+D makes of the Empty: the same settings, the same pointer
    scene.collection.objects.link(copy)
    assert copy.neuvol.decoded == decoded
    assert native.show_frames(scene, render=False) == 2
    assert copy.neuvol.decoded != decoded and copy.neuvol.decoded.parent == copy
    assert obj.neuvol.decoded == decoded and decoded.parent == obj
    assert copy.neuvol.decoded.data.materials[0] != decoded.data.materials[0]  # its own Density Scale driver
    # The decodes ran numba's cached kernels: their cache is in the user directory, not the install folder.
    install = Path(sys.modules[MODULE].__file__).parent
    assert not list(install.rglob("*.nbi")) and not list(install.rglob("*.nbc"))
    assert list(Path(os.environ["NUMBA_CACHE_DIR"]).rglob("*.nbi"))


def test_a_viewport_frame_is_decoded_in_the_background(blank, fuel_asset):
    """Switching to Native Volume or changing frames in the UI starts a job instead of stalling;
    its finish shows the frame, and the next time the frame is shown at once."""
    require_openvdb()
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    native, jobs = addon_module("render.native_volume"), addon_module("jobs")
    obj.neuvol.decode_resolution = (9, 8, 7)  # a frame nobody decoded yet
    assert native.show_frame(scene, obj, wait=False) is None
    job = jobs.job_of(obj, "Decoding")
    assert job is not None and obj.neuvol.decoded is None
    job.work.wait()
    jobs.tick()  # what the timer does in the UI
    assert jobs.job_of(obj, "Decoding") is None
    path = native.show_frame(scene, obj, wait=False)
    assert path is not None and bpy.path.abspath(obj.neuvol.decoded.data.filepath) == str(path)


def test_a_surface_inside_the_volume_hides_only_what_is_behind_it(blank, fuel_asset, tmp_path):
    """An opaque plane through the middle of the volume (the right half of the frame): there the
    front half of the volume lies over the plane and the back half is hidden, as the core renderer
    marching only up to the plane's depth and laying that over it; on the left the whole volume."""
    from support.blender import core_module, emitter

    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    obj.neuvol.density_scale = 1.0  # thin enough for the back half to count
    alone = render_still(scene, tmp_path / "alone.exr")
    target, cam = obj.matrix_world.translation, scene.camera
    plane_depth = target.y - cam.location.y  # the camera looks along +y at the box's centre
    colour = (0.9, 0.6, 0.1)
    big = 50.0 * max(obj.scale)
    emitter("Plane", [(target.x, target.y, -big), (big, target.y, -big), (big, target.y, big),
                      (target.x, target.y, big)], colour)
    got = render_still(scene, tmp_path / "inside.exr")

    inputs = addon_module("render.inputs")
    camera = inputs.scene_camera(scene, blank.evaluated_depsgraph_get())
    asset = addon_module("scene.storage").load_object_asset(obj)
    clipped = core_module("render.cpu_renderer").render(
        core_module("evaluation.evaluator").AssetField(asset), camera.depth_slab(camera.near_depth(), plane_depth),
        inputs.transfer_function(obj), inputs.composite_settings(obj),
        addon_module("scene.placement").box_to_world(np.array(obj.matrix_world))).rgba
    width = got.shape[1]
    left, right = slice(0, width // 2 - 1), slice(width // 2 + 1, width)
    plane = np.array([*colour, 1.0], np.float32)
    want = clipped[:, right] + (1.0 - clipped[:, right, 3:]) * plane
    error = np.abs(got[:, right] - want)
    print(f"inside-surface error: mean {error.mean():.4f}, 99th percentile {np.percentile(error, 99):.4f}, "
          f"max {error.max():.4f}")
    # Within the slab the plane cuts, the volume's part in front is interpolated linearly.
    assert error.mean() < 0.005 and np.percentile(error, 99) < 0.03 and error.max() < 0.15
    np.testing.assert_allclose(got[:, left], alone[:, left], atol=3e-3)
    # Where the volume is, neither of the old answers: all of it in front of the plane, or all behind.
    covered = alone[:, right, 3] > 0.05
    assert covered.sum() > 50
    in_front = alone[:, right] + (1.0 - alone[:, right, 3:]) * plane
    ours, old_front, old_behind = (float(np.abs(x - want)[covered].mean()) for x in (got[:, right], in_front, plane))
    print(f"covered pixels' mean error: slabs {ours:.4f}, all in front {old_front:.4f}, all behind {old_behind:.4f}")
    assert old_front > 4 * ours and old_behind > 4 * ours


def test_a_farm_node_with_a_gpu_marches_on_it(blank, fuel_asset, tmp_path):
    """`blender -b` has no GPU context until a GPU engine renders; with Render Device GPU the
    extension makes one before a Cycles frame, so the volume is marched with Blender's GPU module
    (Mesa's llvmpipe here) instead of falling back to the CPU, and the frame is the CPU's."""
    obj, scene = fuel_in_front_of_a_camera(blank, fuel_asset)
    obj.neuvol.embed = True
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    on_cpu = farm_render(tmp_path / "shot.blend", tmp_path / "cpu.exr", preferences={"render_device": "cpu"})
    assert on_cpu.returncode == 0, on_cpu.stderr[-2000:]
    on_gpu = farm_render(tmp_path / "shot.blend", tmp_path / "gpu.exr", preferences={"render_device": "gpu"})
    log = on_gpu.stdout + on_gpu.stderr
    assert on_gpu.returncode == 0 and "on the CPU" not in log, log[-2000:]
    psnr = core_module("render.image_metrics").psnr
    assert psnr(rendered(tmp_path / "cpu.exr"), rendered(tmp_path / "gpu.exr")) >= 35.0


def test_pack_resources_packs_assets_of_any_size(blank, fuel_asset, tmp_path):
    """An asset kept external (above the Embed Assets Up To size) is embedded by File › External
    Data › Pack Neural Volume Assets, and at each save under Automatically Pack Resources: the
    .blend then renders without the file."""
    storage = sys.modules[f"{MODULE}.addon.scene.storage"]
    shutil.copy(fuel_asset, tmp_path / "big.nvol")
    assert bpy.ops.neuvol.import_volume(filepath=str(tmp_path / "big.nvol")) == {"FINISHED"}
    obj = blank.active_object
    obj.neuvol.embed = False
    assert storage.embedded_bytes(obj) is None
    assert bpy.ops.neuvol.pack_assets() == {"FINISHED"}
    assert obj.neuvol.embed and storage.embedded_bytes(obj) == (tmp_path / "big.nvol").read_bytes()

    obj.neuvol.embed = False
    bpy.data.use_autopack = True
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    (tmp_path / "big.nvol").unlink()
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    obj = bpy.data.objects["big"]
    assert obj.neuvol.embed and storage.load_object_asset(obj).dims == (64, 33, 32)
