"""The add-on behaves like Blender's own tools: jobs survive renames and end cleanly on deletes and
file reloads, cancel always keeps the model, undo/redo step over a job's result, a reopened file
keeps its render image and renders the volume, paths follow Save As, Save Copy, Append and libraries, duplicates
train to their own files, linked objects are refused with a reason, every property explains
itself, and transfer-function presets work like Blender's presets."""
from __future__ import annotations

import importlib
import shutil
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from support.blender import MODULE, bpy, data_file, fake_training_command, require_openvdb
from support.requirements import require_module

pytestmark = pytest.mark.blender

FUEL = "fuel_64x33x32_uint8.raw"


def addon_module(name):
    return importlib.import_module(f"{MODULE}.addon.{name}")


def fake_training(obj, tmp_path, *extra):
    """A background training job for `obj` driven by the stand-in CLI (milliseconds per epoch)."""
    training, ops_compress = addon_module("jobs.training_process"), addon_module("operators.compress")
    work = training.TrainingJob(fake_training_command(str(tmp_path / f"{obj.name}.nvol"), *extra))
    return addon_module("jobs").start(ops_compress.track(obj, work))


def finish(job, timeout=600.0):
    """Run the timer until the job has ended (what Blender's event loop does)."""
    jobs = addon_module("jobs")
    deadline = time.monotonic() + timeout
    while job.id in jobs.JOBS and time.monotonic() < deadline:
        jobs.tick()
        time.sleep(0.02)
    assert job.id not in jobs.JOBS, "the job did not end"


def imported(context, tmp_path=None):
    assert bpy.ops.neuvol.import_volume(filepath=str(data_file(FUEL))) == {"FINISHED"}
    return context.active_object


# ------------------------------------------------------------------------------ jobs


def test_a_renamed_object_gets_its_result(blank, tmp_path):
    obj = imported(blank)
    job = fake_training(obj, tmp_path)
    obj.name = "renamed while training"
    finish(job)
    assert bpy.data.objects["renamed while training"].neuvol.status.startswith("done: 25.00 dB")


def test_deleting_the_object_ends_the_job_without_harm(blank, tmp_path, capsys):
    obj = imported(blank)
    job = fake_training(obj, tmp_path, "--epochs", "20", "--delay", "0.01")
    bpy.data.objects.remove(obj)
    finish(job)
    assert (tmp_path / "fuel.nvol").is_file()  # the process still saved its model


def test_opening_a_file_cancels_the_old_files_jobs(blank, tmp_path):
    jobs = addon_module("jobs")
    obj = imported(blank)
    job = fake_training(obj, tmp_path, "--epochs", "100000", "--delay", "0.01")
    while job.work.last_progress is None:
        job.work.poll()
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)  # load_pre
    assert job.orphaned and job.work.cancelled
    finish(job)
    assert not jobs.JOBS and (tmp_path / "fuel.nvol").is_file()  # stopped early, model kept
    status = SimpleNamespace(layout=_Recorder())
    jobs.draw_status(status, blank)
    assert status.layout.calls == []  # nothing frozen in the status bar


class _Recorder:
    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append(name) or self


def test_esc_cancels_only_over_the_status_bar_or_the_sidebar():
    jobs = addon_module("jobs")
    ui = SimpleNamespace(type="UI", x=700, y=0, width=100, height=500)
    window_region = SimpleNamespace(type="WINDOW", x=0, y=0, width=800, height=500)
    areas = [SimpleNamespace(type="VIEW_3D", x=0, y=0, width=800, height=500, regions=[window_region, ui]),
             SimpleNamespace(type="TIMELINE", x=0, y=500, width=800, height=100, regions=[]),
             SimpleNamespace(type="STATUSBAR", x=0, y=600, width=800, height=20, regions=[])]
    assert jobs.esc_cancels(areas, 750, 100)  # the sidebar with the panel
    assert jobs.esc_cancels(areas, 10, 610)  # the status bar with the progress
    assert not jobs.esc_cancels(areas, 300, 100)  # the viewport itself: Esc is for the viewport
    assert not jobs.esc_cancels(areas, 300, 550)  # the timeline: Esc stops playback, not training


@pytest.mark.slow  # a real training: the stand-in CLI covers the same plumbing by default
def test_two_cancels_keep_the_best_model_with_the_real_cli(blank, tmp_path):
    require_module("torch")
    jobs = addon_module("jobs")
    obj = imported(blank)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    assert bpy.ops.neuvol.compress(ratio=4, time_limit=60, device="cpu", wait=False) == {"FINISHED"}
    job = jobs.job_of(obj, "Training")
    deadline = time.monotonic() + 600  # a bound for a hung child only: a busy machine takes what it takes
    while job.work.last_progress is None and time.monotonic() < deadline:
        job.work.poll()
        time.sleep(0.05)
    assert job.work.last_progress is not None
    jobs.cancel(job)
    jobs.cancel(job)  # an impatient second click
    bpy.ops.neuvol.cancel_compress()  # and the panel's Cancel
    finish(job, timeout=600)
    s = obj.neuvol
    assert s.status.startswith("stopped early") and (tmp_path / "fuel.nvol").is_file()
    assert s.asset_bytes == (tmp_path / "fuel.nvol").stat().st_size


def test_undo_and_redo_step_over_a_background_result(blank, tmp_path):
    obj = imported(blank)
    bpy.ops.ed.undo_push(message="before training")
    job = fake_training(obj, tmp_path)
    finish(job)  # the finish pushes its own undo step
    obj = bpy.data.objects["fuel"]
    assert obj.neuvol.status.startswith("done")
    bpy.ops.ed.undo()
    assert bpy.data.objects["fuel"].neuvol.status == ""
    bpy.ops.ed.redo()
    assert bpy.data.objects["fuel"].neuvol.status.startswith("done: 25.00 dB")


def test_a_retrain_keeps_the_previous_model_for_undo(blank, tmp_path):
    """Retraining writes a new file beside the asset instead of over it, so Ctrl+Z (which puts
    back the path and the embedded copy) finds the previous model, file and embedded copy alike."""
    ops_compress, storage = addon_module("operators.compress"), addon_module("scene.storage")
    training, jobs = addon_module("jobs.training_process"), addon_module("jobs")
    obj = imported(blank)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))

    def train(epochs):
        output = ops_compress.training_output(bpy.data.objects["fuel"])
        work = training.TrainingJob(fake_training_command(str(output), "--epochs", str(epochs)), output=str(output))
        finish(jobs.start(ops_compress.track(bpy.data.objects["fuel"], work)))
        return output

    first = train(1)
    assert first == tmp_path / "fuel.nvol"
    bpy.ops.ed.undo_push(message="trained once")
    second = train(2)
    assert second == tmp_path / "fuel.2.nvol" and first.read_bytes() != second.read_bytes()
    obj = bpy.data.objects["fuel"]
    assert storage.asset_file(obj) == second and storage.embedded_bytes(obj) == second.read_bytes()
    bpy.ops.ed.undo()
    obj = bpy.data.objects["fuel"]
    assert storage.asset_file(obj) == first and storage.embedded_bytes(obj) == first.read_bytes()
    bpy.ops.ed.redo()
    assert storage.asset_file(bpy.data.objects["fuel"]) == second
    assert train(3) == tmp_path / "fuel.3.nvol"  # never over a model undo or redo can reach


def test_a_background_render_and_decode_run_as_jobs(blank, fuel_asset, tmp_path):
    require_openvdb()
    jobs = addon_module("jobs")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    _camera(blank)
    assert bpy.ops.neuvol.render(wait=False, filepath=str(tmp_path / "r.exr")) == {"FINISHED"}
    job = jobs.job_of(obj, "Rendering")
    assert job is not None and not bpy.ops.neuvol.render.poll()  # one render of an object at a time
    finish(job)
    assert (tmp_path / "r.exr").is_file() and "Neural Volume Render" in bpy.data.images
    assert bpy.ops.neuvol.decode_to_volume(wait=False, resolution=(8, 8, 8)) == {"FINISHED"}
    finish(jobs.job_of(obj, "Decoding"))
    assert obj.neuvol.decoded is not None


def test_a_cancelled_render_stores_nothing(blank, fuel_asset, tmp_path):
    jobs = addon_module("jobs")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    _camera(blank, size=(320, 240))
    assert bpy.ops.neuvol.render(wait=False, filepath=str(tmp_path / "r.exr")) == {"FINISHED"}
    job = jobs.job_of(obj, "Rendering")
    jobs.cancel(job)
    finish(job)
    assert job.work.error == "cancelled" and not (tmp_path / "r.exr").exists()


def _camera(context, size=(40, 30)):
    from mathutils import Vector

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    context.scene.collection.objects.link(cam)
    cam.location = (0.0, -6.0, 1.0)
    cam.rotation_euler = (Vector((0, 0, 0)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    context.scene.camera = cam
    context.scene.render.resolution_x, context.scene.render.resolution_y = size
    context.scene.render.resolution_percentage = 100


# --------------------------------------------------------------------------- files


def test_a_reopened_file_keeps_its_render_image_and_renders_the_volume(blank, fuel_asset, tmp_path):
    from neuvol.core.render.image_files import load_exr

    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    blank.active_object.neuvol.density_scale = 3.0
    _camera(blank)
    assert bpy.ops.neuvol.render() == {"FINISHED"}
    before = np.empty(40 * 30 * 4, dtype=np.float32)
    bpy.data.images["Neural Volume Render"].pixels.foreach_get(before)
    assert before.reshape(-1, 4)[:, 3].max() > 0.05
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    image = bpy.data.images["Neural Volume Render"]
    assert image.packed_file is not None
    after = np.empty(40 * 30 * 4, dtype=np.float32)
    image.pixels.foreach_get(after)
    np.testing.assert_allclose(after, before, atol=1e-6)  # float EXR, not an 8-bit PNG and not black

    scene = bpy.context.scene  # and F12 of the reopened file shows the volume as rendered before
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(tmp_path / "f12.exr")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    got, _ = load_exr(tmp_path / "f12.exr")
    # F12 marches in slabs of depth (to lay the volume around scene surfaces), each starting its
    # samples at its own near plane: the same volume, sampled a little differently.
    from neuvol.core.render.image_metrics import psnr
    assert psnr(before.reshape(30, 40, 4)[::-1], got) >= 35.0


def test_save_as_and_save_copy_keep_the_files_found(blank, fuel_asset, tmp_path):
    storage = addon_module("scene.storage")
    first = tmp_path / "a" / "scene.blend"
    first.parent.mkdir()
    shutil.copy(fuel_asset, first.parent / "fuel.nvol")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    bpy.ops.wm.save_as_mainfile(filepath=str(first))
    storage.set_path(obj, "asset_path", first.parent / "fuel.nvol")
    obj[storage.PATHS_KEY] = {}  # prove the remap itself, without the recorded absolute path
    assert obj.neuvol.asset_path == "//fuel.nvol"

    copy = tmp_path / "copies" / "copy.blend"
    copy.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(copy), copy=True)
    assert obj.neuvol.asset_path == "//fuel.nvol"  # the open file stays where it was
    moved = tmp_path / "b" / "deeper" / "scene.blend"
    moved.parent.mkdir(parents=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(moved))
    assert obj.neuvol.asset_path == "//../../a/fuel.nvol"
    assert storage.asset_file(obj) == first.parent / "fuel.nvol"
    name = obj.name
    bpy.ops.wm.open_mainfile(filepath=str(copy))
    assert storage.asset_file(bpy.data.objects[name]) == first.parent / "fuel.nvol"


def test_append_and_link_resolve_against_their_library(blank, fuel_asset, tmp_path):
    storage = addon_module("scene.storage")
    library = tmp_path / "assets" / "lib.blend"
    library.parent.mkdir()
    shutil.copy(fuel_asset, library.parent / "fuel.nvol")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    storage.set_path(obj, "asset_path", library.parent / "fuel.nvol")
    obj[storage.PATHS_KEY] = {}
    bpy.ops.wm.save_mainfile()

    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    shot = tmp_path / "shots" / "shot.blend"
    shot.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(shot))
    with bpy.data.libraries.load(str(library), link=True) as (src, dst):
        dst.objects = ["fuel"]
    linked = dst.objects[0]
    assert linked.library is not None and storage.asset_file(linked) == library.parent / "fuel.nvol"
    bpy.context.scene.collection.objects.link(linked)
    bpy.context.view_layer.objects.active = linked
    assert not bpy.ops.neuvol.compress.poll()  # linked data is read-only
    if not hasattr(bpy.app.handlers, "blend_import_post"):
        return  # Blender 4.2: an appended object finds its files through the recorded absolute path
    bpy.ops.wm.append(filepath=str(library / "Object" / "fuel"), directory=str(library / "Object"), filename="fuel")
    appended = next(o for o in bpy.data.objects if o.library is None and o.neuvol.is_neural)
    assert appended.neuvol.asset_path == "//../assets/fuel.nvol"
    assert storage.asset_file(appended) == library.parent / "fuel.nvol"


def test_missing_files_are_reported_and_found(blank, fuel_asset, tmp_path):
    storage = addon_module("scene.storage")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    obj.neuvol.asset_path = str(tmp_path / "old" / "fuel.nvol")
    obj[storage.PATHS_KEY] = {}
    missing = storage.missing_files()
    assert [(o.name, prop) for o, prop, _ in missing] == [(obj.name, "asset_path")]
    found = tmp_path / "library" / "volumes"
    found.mkdir(parents=True)
    shutil.copy(fuel_asset, found / "fuel.nvol")
    assert storage.find_missing(str(tmp_path / "library")) == (1, 0)
    assert storage.asset_file(obj) == found / "fuel.nvol" and not storage.missing_files()


def test_a_duplicate_trains_to_its_own_file(blank, tmp_path):
    require_module("torch")
    obj = imported(blank)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    assert bpy.ops.neuvol.compress(ratio=4, epochs=1, device="cpu") == {"FINISHED"}
    original_bytes = (tmp_path / "fuel.nvol").read_bytes()
    copy = obj.copy()  # what Shift+D does to the properties
    blank.scene.collection.objects.link(copy)
    blank.view_layer.objects.active = copy
    assert copy.neuvol.asset_path == obj.neuvol.asset_path
    assert bpy.ops.neuvol.compress(ratio=4, epochs=1, device="cpu") == {"FINISHED"}
    name = bpy.path.clean_name(copy.name)  # fuel.001 -> fuel_001
    assert copy.neuvol.asset_path == f"//{name}.nvol" and (tmp_path / f"{name}.nvol").is_file()
    assert (tmp_path / "fuel.nvol").read_bytes() == original_bytes


def test_unsaved_files_keep_their_caches_apart(blank):
    package = addon_module("package")
    first = package.cache_dir("assets")
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)  # another new file
    assert package.cache_dir("assets") != first


# ------------------------------------------------------------------------------ UI


def test_every_property_has_a_tooltip(addon):
    props = addon_module("properties")
    structs = {cls.__name__: cls.bl_rna for cls in (*props.CLASSES, addon_module("preferences").NeuvolPreferences)}
    for name in dir(bpy.ops.neuvol):  # every operator the extension registered
        structs[f"neuvol.{name}"] = getattr(bpy.ops.neuvol, name).get_rna_type()
    missing = [f"{owner}.{prop.identifier}" for owner, rna in structs.items() for prop in rna.properties
               if prop.identifier not in {"rna_type", "bl_idname", "name"} and not prop.is_hidden
               and not prop.description.strip()]
    assert missing == [], "\n".join(missing)
    for owner, rna in structs.items():  # every enum choice explains itself too
        for prop in rna.properties:
            if prop.type == "ENUM" and not prop.is_hidden:
                assert all(item.description for item in prop.enum_items), f"{owner}.{prop.identifier}"


def test_transfer_function_presets(blank, tmp_path, monkeypatch):
    from neuvol.core.render.transfer import load_tf, resolve_tf

    presets = addon_module("operators.tf_presets")
    monkeypatch.setattr(presets, "user_folder", lambda create=False: tmp_path / "presets")
    obj = imported(blank)
    assert set(presets.presets()) >= {"bone", "fire", "smoke", "grayscale"}
    assert bpy.ops.neuvol.tf_preset_apply(name="fire") == {"FINISHED"}
    fire = resolve_tf("fire")
    ramp = obj.neuvol.transfer_function.color_ramp
    got = np.array([[e.position, *e.color] for e in ramp.elements])
    np.testing.assert_allclose(got, fire.points, atol=1e-6)
    assert obj.neuvol.density_scale == pytest.approx(fire.opacity_scale)
    ramp.elements[1].color = (0.1, 0.2, 0.3, 0.4)
    assert bpy.ops.neuvol.tf_preset_add(name="my look") == {"FINISHED"}
    mine = load_tf(tmp_path / "presets" / "my look.json")  # core's format: the CLI reads it too
    np.testing.assert_allclose(mine.points[1], [fire.points[1][0], 0.1, 0.2, 0.3, 0.4], atol=1e-6)
    assert "my look" in presets.presets()
    assert bpy.ops.neuvol.tf_preset_remove(name="my look") == {"FINISHED"}
    assert "my look" not in presets.presets()
    with pytest.raises(RuntimeError, match="not one of your presets"):
        bpy.ops.neuvol.tf_preset_remove(name="fire")


def test_a_failed_or_copy_save_leaves_the_open_files_paths_alone(blank, fuel_asset, tmp_path):
    storage = addon_module("scene.storage")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    unsaved = storage.cache_dir("assets") / "fuel.nvol"
    shutil.copy(fuel_asset, unsaved)
    obj.neuvol.asset_path = str(unsaved)  # trained before the first save
    copy = tmp_path / "copy" / "copy.blend"
    copy.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(copy), copy=True)
    assert obj.neuvol.asset_path == str(unsaved)  # the open, unsaved file keeps its own asset
    assert (copy.parent / "fuel.nvol").is_file()  # the copy got one next to it

    saved = tmp_path / "a" / "scene.blend"
    saved.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(saved))
    assert obj.neuvol.asset_path == "//fuel.nvol"
    with pytest.raises(RuntimeError):
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "no" / "such" / "folder" / "x.blend"))
    assert obj.neuvol.asset_path == "//fuel.nvol" and storage.asset_file(obj) == saved.parent / "fuel.nvol"


def test_a_failing_finish_does_not_stop_the_other_jobs(blank, tmp_path):
    jobs, background = addon_module("jobs"), addon_module("jobs.worker")
    broken = jobs.start(jobs.Job("Rendering", "broken", background.WorkerJob(lambda job: 1),
                                 finish=lambda job, obj: 1 / 0))
    gate = threading.Event()  # the slow job runs until the test lets it end, however slow the machine
    slow = jobs.start(jobs.Job("Rendering", "slow", background.WorkerJob(lambda job: gate.wait(600) and 2),
                               finish=lambda job, obj: "slow done"))
    broken.work._thread.join()
    assert jobs.tick() is not None  # the broken one is reported and gone, the timer goes on
    assert broken.id not in jobs.JOBS and slow.id in jobs.JOBS
    gate.set()
    finish(slow)


def test_a_large_preset_fits_a_ramp_and_a_deleted_decode_comes_back(blank, fuel_asset, tmp_path, monkeypatch):
    require_openvdb()
    presets = addon_module("operators.tf_presets")
    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = blank.active_object
    x = np.linspace(0, 1, 100)
    presets.apply_points(obj.neuvol.transfer_function, np.column_stack([x, x, x ** 2, 1 - x, x]))
    ramp = obj.neuvol.transfer_function.color_ramp
    assert len(ramp.elements) == presets.MAX_STOPS and ramp.elements[-1].position == pytest.approx(1.0)
    assert bpy.ops.neuvol.decode_to_volume(resolution=(8, 8, 8)) == {"FINISHED"}
    bpy.data.objects.remove(obj.neuvol.decoded)
    assert bpy.ops.neuvol.decode_to_volume(resolution=(8, 8, 8)) == {"FINISHED"}
    assert obj.neuvol.decoded.users_collection  # made again and visible, not the deleted one


def test_the_viewport_shows_the_training_snapshot_until_the_asset_is_saved(blank, tmp_path, fuel_asset):
    """While an object trains, what the viewport draws is the training's latest snapshot
    (NAME.training.nvol beside the asset); once training saved the asset, the asset."""
    viewport, training, jobs = addon_module("render.viewport"), addon_module("jobs.training_process"), addon_module("jobs")
    obj = imported(blank)
    out = tmp_path / "fuel.nvol"
    obj.neuvol.asset_path = str(out)
    assert not viewport.has_preview(obj)
    work = training.TrainingJob(fake_training_command(str(out), "--epochs", "100000", "--delay", "0.01",
                                                      "--snapshot-from", str(fuel_asset)), output=str(out))
    job = jobs.start(addon_module("operators.compress").track(obj, work))
    snapshot = tmp_path / "fuel.training.nvol"
    deadline = time.monotonic() + 600  # a bound for a hung child only
    while not snapshot.exists() and time.monotonic() < deadline:
        jobs.tick()
        time.sleep(0.02)
    assert viewport.has_preview(obj) and not addon_module("scene.storage").has_asset(obj)
    assert viewport.preview_version(obj)[:2] == ("snapshot", str(snapshot))
    assert viewport.preview_asset(obj).dims == (64, 33, 32)
    during = viewport.view_key(*overlay_view(), addon_module("render.selection").direct(obj))
    jobs.cancel(job)
    finish(job)
    assert not snapshot.exists()
    assert viewport.preview_version(obj)[:2] == ("file", str(out))
    assert viewport.view_key(*overlay_view(), addon_module("render.selection").direct(obj)) != during  # the preview restarts with the asset


def overlay_view():
    from types import SimpleNamespace

    from mathutils import Matrix

    return SimpleNamespace(width=8, height=6), SimpleNamespace(view_matrix=Matrix.Identity(4),
                                                              window_matrix=Matrix.Identity(4))


def test_stale_regenerable_caches_are_pruned_and_nothing_else(addon, tmp_path):
    """Decoded native frames and left-over training hand-overs untouched for STALE_DAYS go; fresh
    ones, assets trained before a first save, preview VDBs and decoded volumes stay."""
    import os

    package = addon_module("package")
    old = time.time() - (package.STALE_DAYS + 1) * 86400.0
    made = {}
    for kind, name in (("native", "frame_a.vdb"), ("native", "frame_b.vdb"), ("training", "fuel-x1"),
                       ("assets", "fuel.nvol"), ("previews", "fuel_64x33x32.vdb"), ("decoded", "fuel.vdb")):
        path = tmp_path / "scene-0123456789" / kind / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if kind == "training":
            path.mkdir()
            (path / "volume.npy").write_bytes(b"x")
            os.utime(path / "volume.npy", (old, old))
        else:
            path.write_bytes(b"x")
        made[kind, name] = path
    for path in made.values():
        if path.name != "frame_b.vdb":
            os.utime(path, (old, old))
    assert package.prune_user_caches(tmp_path) == 2
    gone = {key for key, path in made.items() if not path.exists()}
    assert gone == {("native", "frame_a.vdb"), ("training", "fuel-x1")}
