"""Import a shared raw volume and a VDB, compress with the real CLI in a subprocess, decode to a
native Volume object and render it with Cycles on the CPU."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from support.requirements import require_module

from support.blender import MODULE, bpy, core_module, data_file, require_openvdb

pytestmark = pytest.mark.blender

FUEL = "fuel_64x33x32_uint8.raw"


def addon_module(name):
    return sys.modules[f"{MODULE}.addon.{name}"]


@pytest.fixture
def volume_io(addon):
    return core_module("volume.files")


def test_raw_import_is_fitted_at_the_cursor_with_the_original_shown(blank, volume_io):
    require_openvdb()
    blank.scene.cursor.location = (1.0, 2.0, 3.0)
    path = data_file(FUEL)
    assert bpy.ops.neuvol.import_volume(filepath=str(path), size=2.0) == {"FINISHED"}
    obj = blank.active_object
    s = obj.neuvol
    assert tuple(s.source_dims) == (64, 33, 32) and s.source_dtype == "uint8"
    box = addon_module("scene.placement").box_to_world(obj.matrix_world)
    corners = box @ np.array([[0, 0, 0, 1], [1, 1, 1, 1.0]]).T
    np.testing.assert_allclose(corners[:3, 1] - corners[:3, 0], [2.0, 2.0 * 33 / 64, 1.0], atol=1e-5)
    np.testing.assert_allclose((corners[:3, 0] + corners[:3, 1]) / 2, [1, 2, 3], atol=1e-5)
    original = s.original
    assert original is not None and original.type == "VOLUME" and original.parent == obj
    original.data.grids.load()
    assert original.data.grids["density"] is not None
    # The preview VDB's voxel centres land on the neural object's voxel centres.
    grid = original.data.grids["density"]
    index_to_world = np.array(original.matrix_world) @ np.array(grid.matrix_object)
    want = box @ np.array([[0.5 / 64, 0.5 / 33, 0.5 / 32, 1], [63.5 / 64, 32.5 / 33, 31.5 / 32, 1]]).T
    got = index_to_world @ np.array([[0, 0, 0, 1], [63, 32, 31, 1.0]]).T
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_raw_dims_are_prefilled_from_the_file_name(addon, volume_io):
    props = SimpleProps(filepath=str(data_file(FUEL)))
    assert addon_module("operators.import_volume").NEUVOL_OT_import_volume.check(props, None) is True
    assert tuple(props.dims) == (64, 33, 32) and props.dtype == "uint8"


class SimpleProps:
    def __init__(self, filepath):
        self.filepath, self.dims, self.dtype = filepath, (0, 0, 0), "auto"


def test_compress_decode_and_cycles_render(blank, volume_io, tmp_path):
    require_openvdb()
    require_module("torch")
    core_module("cli.commands")
    path = data_file(FUEL)
    bpy.ops.neuvol.import_volume(filepath=str(path))
    obj = blank.active_object
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    assert bpy.ops.neuvol.compress(ratio=4, epochs=8, device="cpu") == {"FINISHED"}
    s = obj.neuvol
    assert s.asset_path == "//fuel.nvol" and (tmp_path / "fuel.nvol").is_file()
    assert s.asset_bytes == (tmp_path / "fuel.nvol").stat().st_size
    assert s.achieved_ratio > 3 and s.psnr_db > 28 and s.status.startswith("done")
    assert addon_module("jobs").job_of(obj) is None
    # After the first asset exactly one of the two renders: the neural object; the original is kept,
    # excluded, without its file (a packer would ship it), until Show Original compares.
    objects = addon_module("scene.objects")
    assert s.embed and len(obj[addon_module("scene.storage").EMBED_KEY]) == s.asset_bytes
    original_file = s.original.data.get(objects.STASHED_PATH)
    assert s.original.hide_render and s.original.hide_viewport and not obj.hide_render
    assert original_file and s.original.data.filepath == ""
    s.compare_original = True
    assert not s.original.hide_render and obj.hide_render and s.original.data.filepath == original_file
    s.compare_original = False
    assert s.original.hide_render and not obj.hide_render and s.original.data.filepath == ""

    assert bpy.ops.neuvol.decode_to_volume(resolution=(16, 12, 8)) == {"FINISHED"}
    decoded = s.decoded
    assert decoded.type == "VOLUME" and decoded.parent == obj
    back = volume_io.read_volume(bpy.path.abspath(decoded.data.filepath))
    assert back.dims == (16, 12, 8)
    assert 0.0 <= back.data.min() and back.data.max() <= 1.0 and back.data.max() > 0.1

    scene = blank.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.location = (0.0, -6.0, 0.0)
    cam.rotation_euler = (np.pi / 2, 0.0, 0.0)
    scene.camera = cam
    obj.location = (0.0, 0.0, 0.0)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 2
    scene.render.resolution_x, scene.render.resolution_y = 16, 12
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(tmp_path / "cycles.exr")
    assert s.decoded.hide_render  # Final Render "neural": the decoded object would show twice
    s.final_render = "native"
    s.original.hide_render = True  # only the decoded volume renders
    assert not s.decoded.hide_render
    bpy.ops.render.render(write_still=True)
    from neuvol.core.render.image_files import load_exr

    rgba, _ = load_exr(tmp_path / "cycles.exr")
    assert rgba[..., 3].max() > 0.01, "the decoded volume should show in Cycles"
    assert scene.world is not None  # without one Cycles 5.0 renders VDB volumes invisible


def test_vdb_import_and_from_volume_object(blank, volume_io, tmp_path):
    require_openvdb()
    from neuvol.core.volume.volume import Volume

    data = np.full((6, 5, 4), 0.1, dtype=np.float32)  # no zero voxels: VDB keeps the full box
    data[2:4, 1:4, 1:3] = 1.0
    i2w = np.diag([0.5, 0.5, 0.5, 1.0])
    i2w[:3, 3] = (1.0, 0.0, -1.0)
    vdb = tmp_path / "blob.vdb"
    volume_io.write_volume(str(vdb), data, index_to_world=i2w, grid_name="density")

    assert bpy.ops.neuvol.import_volume(filepath=str(vdb)) == {"FINISHED"}
    obj = blank.active_object
    assert tuple(obj.neuvol.source_dims) == (4, 5, 6) and obj.neuvol.source_grid == "density"
    np.testing.assert_allclose(addon_module("scene.placement").box_to_world(obj.matrix_world),
                               Volume(data, index_to_world=i2w).normalised_to_world(), atol=1e-5)
    original = obj.neuvol.original
    np.testing.assert_allclose(np.array(original.matrix_world), np.eye(4), atol=1e-6)

    native = bpy.data.objects.new("native", bpy.data.volumes.new("native"))
    native.data.filepath = str(vdb)
    blank.scene.collection.objects.link(native)
    native.location = (0.0, 3.0, 0.0)
    blank.view_layer.objects.active = native
    assert bpy.ops.neuvol.from_volume_object() == {"FINISHED"}
    made = blank.active_object
    assert made.neuvol.is_neural and made.neuvol.original == native
    want = np.array(native.matrix_world) @ Volume(data, index_to_world=i2w).normalised_to_world()
    np.testing.assert_allclose(addon_module("scene.placement").box_to_world(made.matrix_world), want, atol=1e-5)
