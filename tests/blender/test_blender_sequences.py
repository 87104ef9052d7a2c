"""VDB sequences in Blender, on real smoke-plume frames: importing a pattern, a numbered file with
its siblings, a selection, a native sequence Volume and a fluid cache; the training arguments and
progress of a sequence; decoding to a native Volume sequence that plays in step with the neural
object."""
from __future__ import annotations

import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from support.blender import FAKE_CLI, MODULE, ROOT, bpy, core_module, require_openvdb
from support.requirements import require, require_module

pytestmark = pytest.mark.blender

SMOKE = ROOT.parent / "shared" / "data" / "sequences" / "smoke_plume" / "vdb"


@pytest.fixture(scope="module", autouse=True)
def _vdb_frames(addon):
    require_openvdb()  # these sequences are VDB frames


def addon_module(name):
    return sys.modules[f"{MODULE}.addon.{name}"]


def smoke_file(n: int) -> Path:
    path = SMOKE / f"smoke_{n:04d}_64x96x64.vdb"
    require(path.is_file(), f"shared data {path}")
    return path


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory) -> Path:
    """Smoke frames 0-4 copied as smoke_0001.vdb .. smoke_0005.vdb: the frame number right before
    the extension, the way Blender names and plays volume sequences."""
    folder = tmp_path_factory.mktemp("smoke")
    for n in range(5):
        shutil.copy(smoke_file(n), folder / f"smoke_{n + 1:04d}.vdb")
    return folder


@pytest.fixture(scope="module")
def plume_asset(smoke_dir, tmp_path_factory) -> Path:
    """A sequence asset of frames 1-5 (keyframes 1, 3, 5), one epoch through core's API."""
    require_module("torch")
    from neuvol.core.asset.format import save_asset
    from neuvol.core import CompressSettings, compress_sequence
    from neuvol.core.volume.sequence import read_sequence

    seq = read_sequence(smoke_dir / "smoke_####.vdb")
    result = compress_sequence(seq, CompressSettings(epochs=1, keyframe_every=2, threads=2))
    path = tmp_path_factory.mktemp("assets") / "plume.nvol"
    save_asset(result.asset, path)
    return path


def native_frame(volume_object) -> int | None:
    """The file number a native Volume sequence loads at the current scene frame (None: none)."""
    frame = volume_object.data.grids.frame
    return None if frame == 2**31 - 1 else frame


def test_pattern_import_records_the_sequence_and_its_original_plays_alike(blank, smoke_dir):
    from neuvol.core.volume.sequence import scan_sequence

    assert bpy.ops.neuvol.import_volume(filepath=str(smoke_dir / "smoke_####.vdb"), frames="2-4") == {"FINISHED"}
    obj = blank.active_object
    s = obj.neuvol
    box = scan_sequence(smoke_dir / "smoke_####.vdb", frames=[2, 3, 4])
    assert Path(s.source_path) == smoke_dir / "smoke_####.vdb"
    assert (s.source_frames, s.source_frame_count, s.source_grid) == ("2-4", 3, "density")
    assert tuple(s.source_dims) == box.dims and s.original_bytes == box.nbytes  # every frame's bytes
    np.testing.assert_allclose(addon_module("scene.placement").box_to_world(obj.matrix_world), box.normalised_to_world(),
                               atol=1e-6)
    assert obj[addon_module("scene.scene_time").OFFSET_KEY] == 1.0  # scene frame 1 shows frame 2, as Blender's import does
    original = s.original
    assert original.data.is_sequence and original.data.sequence_mode == "EXTEND"
    for f in range(-1, 7):
        blank.scene.frame_set(f)
        assert native_frame(original) == min(max(f + 1, 2), 4)


def test_a_numbered_file_brings_its_siblings_and_a_selection_its_files(blank, smoke_dir):
    first = smoke_file(0)
    assert bpy.ops.neuvol.import_volume(filepath=str(smoke_file(2)), frames="0-3") == {"FINISHED"}
    s = blank.active_object.neuvol
    assert Path(s.source_path) == SMOKE / "smoke_####_64x96x64.vdb" and s.source_frames == "0-3"
    # Blender would take the 64 before .vdb for the frame number: the original shows frame 0 still.
    assert not s.original.data.is_sequence and Path(s.original.data.filepath) == first

    assert bpy.ops.neuvol.import_volume(filepath=str(smoke_file(2)), use_sequence=False) == {"FINISHED"}
    assert blank.active_object.neuvol.source_frames == "" and blank.active_object.neuvol.source_frame_count == 0

    names = ["smoke_0001.vdb", "smoke_0003.vdb", "smoke_0004.vdb"]
    assert bpy.ops.neuvol.import_volume(filepath=str(smoke_dir / names[0]), directory=str(smoke_dir),
                                        files=[{"name": n} for n in names]) == {"FINISHED"}
    s = blank.active_object.neuvol
    assert Path(s.source_path) == smoke_dir / "smoke_####.vdb"
    assert (s.source_frames, s.source_frame_count) == ("1,3-4", 3)

    with pytest.raises(RuntimeError, match="frame 6 is missing"):
        bpy.ops.neuvol.import_volume(filepath=str(smoke_dir / "smoke_####.vdb"), frames="5-7")
    with pytest.raises(RuntimeError, match="Frames applies to sequences"):
        bpy.ops.neuvol.import_volume(filepath=str(smoke_dir / "smoke_0001.vdb"), frames="1-3", use_sequence=False)


def test_native_sequence_volume_and_neural_object_show_the_same_frame(blank, smoke_dir, plume_asset):
    frames = addon_module("scene.scene_time")
    volume = bpy.data.volumes.new("plume")
    volume.filepath = str(smoke_dir / "smoke_0001.vdb")
    volume.is_sequence = True
    volume.frame_start, volume.frame_offset, volume.frame_duration = 20, 0, 5
    volume.sequence_mode = "EXTEND"
    native = bpy.data.objects.new("plume", volume)
    blank.scene.collection.objects.link(native)
    native.location = (0.0, 0.0, 1.0)
    blank.view_layer.objects.active = native
    assert bpy.ops.neuvol.from_volume_object() == {"FINISHED"}
    obj = blank.active_object
    s = obj.neuvol
    assert s.original == native and Path(s.source_path) == smoke_dir / "smoke_####.vdb"
    assert (s.source_frames, s.source_frame_count) == ("1-5", 5) and obj[frames.OFFSET_KEY] == -19.0
    s.asset_path = str(plume_asset)
    seen = set()
    for f in range(15, 31):
        blank.scene.frame_set(f)  # frame_change_post: the object's time follows the scene frame
        t = frames.object_time(obj)
        assert native_frame(native) == t
        seen.add(t)
    assert seen == {1.0, 2.0, 3.0, 4.0, 5.0}


def fluid_domain(context, cache: Path):
    """A smoke domain (a 2x2x2 cube scaled to 2x2x4 at (1, 2, 3), 64 cells on its longest side)
    whose cache folder is `cache`; Mantaflow never runs (the modifier is off in viewport and
    render: the bpy module's Mantaflow cannot simulate, and a reset would empty the folder)."""
    mesh = bpy.data.meshes.new("Domain")
    corners = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    mesh.from_pydata(corners, [], [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    domain = bpy.data.objects.new("Domain", mesh)
    context.scene.collection.objects.link(domain)
    domain.location, domain.scale = (1.0, 2.0, 3.0), (1.0, 1.0, 2.0)
    fluid = domain.modifiers.new("Fluid", "FLUID")
    fluid.show_viewport = fluid.show_render = False
    fluid.fluid_type = "DOMAIN"
    d = fluid.domain_settings
    d.domain_type, d.cache_data_format, d.use_adaptive_domain = "GAS", "OPENVDB", False
    d.cache_directory, d.resolution_max = str(cache), 64
    d.cache_frame_start, d.cache_frame_end, d.cache_frame_offset = 1, 3, 2
    context.view_layer.objects.active = domain
    return domain


def test_fluid_cache_imports_its_density_frames_in_the_domains_cells(blank, tmp_path):
    from neuvol.core.volume.sequence import scan_sequence

    cache = tmp_path / "cache_fluid"
    domain = fluid_domain(blank, cache)
    with pytest.raises(RuntimeError, match="no baked fluid_data"):
        bpy.ops.neuvol.from_fluid_domain()
    (cache / "data").mkdir(parents=True)
    (cache / "config").mkdir()
    for n in range(1, 5):  # Blender numbers cache files by scene frame, from 1
        shutil.copy(smoke_file(n - 1), cache / "data" / f"fluid_data_{n:04d}.vdb")
    assert bpy.ops.neuvol.from_fluid_domain() == {"FINISHED"}
    obj = blank.active_object
    s = obj.neuvol
    pattern = cache / "data" / "fluid_data_####.vdb"
    assert Path(s.source_path) == pattern and s.source_grid == "density"
    assert (s.source_frames, s.source_frame_count) == ("1-3", 3)  # the domain's cache range
    assert obj[addon_module("scene.scene_time").OFFSET_KEY] == -2.0 and s.original == domain

    # Cached cell (i, j, k) is the domain's cell: 32 x 32 x 64 cells over the cube [-1, 1]^3.
    box = scan_sequence(pattern, frames=[1, 2, 3])
    first_cell = box.index_to_world[:3, 3] / np.diag(box.index_to_world)[:3]  # Mantaflow: index x voxel size
    cell = 2.0 / np.array([32, 32, 64])
    lo = -1.0 + first_cell * cell  # the first voxel's centre is p0 + (first_cell + 0.5) * cell
    hi = lo + np.array(box.dims) * cell
    world = np.array(domain.matrix_world)
    got = addon_module("scene.placement").box_to_world(obj.matrix_world) @ np.array([[0, 0, 0, 1], [1, 1, 1, 1.0]]).T
    np.testing.assert_allclose(got, world @ np.array([[*lo, 1], [*hi, 1]]).T, atol=1e-5)

    assert bpy.ops.neuvol.import_volume(filepath=str(cache) + "/") == {"FINISHED"}  # the folder alone
    s = blank.active_object.neuvol
    assert Path(s.source_path) == pattern and s.source_frames == "1-4"


def test_sequence_training_arguments_and_progress(blank, smoke_dir, tmp_path):
    NeuvolError = sys.modules[f"{MODULE}.core.errors"].NeuvolError  # the installed extension's own class
    ops_compress = addon_module("operators.compress")
    training = addon_module("jobs.training_process")
    assert bpy.ops.neuvol.import_volume(filepath=str(smoke_dir / "smoke_0002.vdb")) == {"FINISHED"}
    obj = blank.active_object
    s = obj.neuvol
    s.keyframe_every, s.train_every = 2, 2
    out = str(tmp_path / "plume.nvol")
    folder = tmp_path / "handover"
    folder.mkdir()
    settings = ops_compress.object_settings(obj, ratio=200, time_limit=30, device="cpu", max_bytes=0)
    assert (settings.keyframe_every, settings.train_every, settings.network.time_encoding) == (2, 2, "direct")
    source, args = ops_compress.training_args(obj, out, settings, folder)
    # What the real CLI makes of them: the object's settings, on the frames handed over as .npz files
    # (the training Python may have no OpenVDB).
    parsed = core_module("cli").build_parser().parse_args(args)
    assert core_module("cli.arguments").compress_settings(parsed, sequence=True) == settings
    assert (parsed.input, parsed.output, parsed.frames) == (str(folder / "smoke_####.npz"), out, "1-5")
    assert not any(folder.iterdir())  # written on the job's worker thread, not here
    source.write_handover()
    read_sequence = sys.modules[f"{MODULE}.core.volume.sequence"].read_sequence
    handed, original = read_sequence(args[1], frames=[1, 2, 3, 4, 5]), read_sequence(str(smoke_dir / "smoke_####.vdb"))
    assert np.array_equal(handed.data, original.data) and handed.dims == original.dims
    np.testing.assert_array_equal(handed.index_to_world, original.index_to_world)
    assert handed.source == original.source and handed.paths == original.paths  # the asset names the VDBs

    statuses = []
    job = ops_compress.track(obj, training.TrainingJob([sys.executable, str(FAKE_CLI), *args, "--epochs", "5"]))
    addon_module("jobs").run_blocking(job, on_progress=lambda w: statuses.append(w.status))
    assert any(t.startswith("epoch 5/5 · 3 training frames · 25.0 dB") for t in statuses)  # frames 1, 3, 5
    assert s.status.startswith("done: 25.00 dB over 5 frames (3 keyframes)")

    s.source_frames = "1-7"
    with pytest.raises(NeuvolError, match="frame 6 is missing"):
        ops_compress.training_args(obj, out, settings, folder)


@pytest.mark.slow  # a real sequence training then a decode: most of a minute
def test_compress_then_decode_to_a_native_sequence_in_step(blank, smoke_dir, tmp_path):
    require_module("torch")
    from neuvol.core.volume.files import read_volume

    frames = addon_module("scene.scene_time")
    storage = addon_module("scene.storage")
    assert bpy.ops.neuvol.import_volume(filepath=str(smoke_dir / "smoke_####.vdb"), frames="1-3") == {"FINISHED"}
    obj = blank.active_object
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    assert bpy.ops.neuvol.compress(ratio=2, epochs=3, device="cpu") == {"FINISHED"}
    s = obj.neuvol
    asset = storage.load_object_asset(obj)
    assert asset.keyframes == [1.0, 3.0] and asset.header["sequence"]["frames"] == [1, 2, 3]
    assert s.original_bytes == asset.header["source"]["bytes"] and "over 3 frames" in s.status
    assert asset.header["training"]["epochs"] == 3

    obj[frames.OFFSET_KEY] = 3.0  # scene frame f shows source frame f + 3
    assert bpy.ops.neuvol.decode_to_volume(resolution=(8, 8, 8)) == {"FINISHED"}
    decoded = s.decoded
    files = sorted((tmp_path / "smoke_decoded").iterdir())
    assert [f.name for f in files] == [f"smoke_decoded_{n:04d}.vdb" for n in (1, 2, 3)]
    assert Path(bpy.path.abspath(decoded.data.filepath)) == files[0] and decoded.parent == obj
    data = [read_volume(f).data for f in files]
    assert all(d.max() > 0.05 and d.max() <= 1.0 for d in data) and not np.array_equal(data[0], data[2])
    volume = decoded.data
    assert volume.is_sequence and volume.sequence_mode == "EXTEND"
    for f in range(-5, 4):
        blank.scene.frame_set(f)
        assert native_frame(decoded) == frames.object_time(obj)
    # editing the offset re-times the decoded sequence and restarts the preview
    key_before = addon_module("render.viewport").view_key(types.SimpleNamespace(width=4, height=4), _Region3D(), addon_module("render.selection").direct(obj))
    obj[frames.OFFSET_KEY] = -1.0
    obj.update_tag()  # what editing the field in the panel does
    blank.view_layer.update()
    assert addon_module("render.viewport").view_key(types.SimpleNamespace(width=4, height=4), _Region3D(), addon_module("render.selection").direct(obj)) != key_before
    for f in range(-2, 7):
        blank.scene.frame_set(f)
        assert native_frame(decoded) == frames.object_time(obj)


class _Region3D:
    view_matrix = window_matrix = ((1.0, 0.0), (0.0, 1.0))


def test_playback_decodes_the_next_frames_ahead(blank, plume_asset, tmp_path):
    """A sequence shown as a native volume in the UI: while the animation plays, the frames after
    the playhead are decoded in the background one after another (AHEAD of them), so playback
    finds them ready; without playback nothing is decoded ahead."""
    require_openvdb()
    native_volume, jobs = addon_module("render.native_volume"), addon_module("jobs")
    assert bpy.ops.neuvol.import_volume(filepath=str(plume_asset)) == {"FINISHED"}
    obj = blank.active_object
    obj.neuvol.decode_resolution = (8, 8, 8)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "play.blend"))
    scene = blank.scene
    scene.frame_set(1)
    obj.neuvol.final_render = "native"  # shows (decodes) frame 1

    def run_jobs():
        while jobs.JOBS:
            jobs.tick()

    run_jobs()
    asset, dims = addon_module("scene.storage").load_object_asset(obj), (8, 8, 8)
    ahead = [native_volume.frame_file(asset, 1.0 + k, dims) for k in range(1, native_volume.AHEAD + 1)]
    assert not native_volume.decode_ahead(scene, obj, playing=False) and not any(p.exists() for p in ahead)
    assert native_volume.show_frame(scene, obj, wait=False, playing=True) is not None
    run_jobs()  # each finished frame starts the next while the animation plays
    assert all(p.is_file() for p in ahead)
    assert native_volume.decode_ahead(scene, obj, playing=True) is False  # all there: nothing to do
