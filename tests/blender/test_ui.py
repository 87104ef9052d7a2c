"""The sidebar panels and the preferences draw without error in every state an artist meets,
checked against the real RNA (tests/support/drawing.py), and show what they should."""
from __future__ import annotations

import importlib
from types import SimpleNamespace

import pytest

from support.blender import MODULE, bpy, data_file, fake_training_command
from support import drawing

pytestmark = pytest.mark.blender


def addon_module(name):
    return importlib.import_module(f"{MODULE}.addon.{name}")


def draw_panels(context) -> dict[str, drawing.Layout]:
    drawn = {}
    for cls in addon_module("ui.panels").CLASSES:
        layout = drawing.draw(bpy, cls, context)
        if layout is not None:
            drawn[cls.__name__] = layout
    return drawn


def draw_preferences(context) -> drawing.Layout:
    prefs = addon_module("preferences")
    return drawing.draw(bpy, prefs.NeuvolPreferences, context, addon_module("package").preferences())


def test_the_stand_in_layout_catches_what_blender_would_reject(blank):
    layout = drawing.Layout(bpy)
    with pytest.raises(drawing.DrawError, match="no property 'no_such_prop'"):
        layout.prop(blank.scene, "no_such_prop")
    with pytest.raises(drawing.DrawError, match="not registered"):
        layout.operator("neuvol.no_such_operator")
    with pytest.raises(drawing.DrawError, match="unknown icon"):
        layout.label(text="x", icon="NO_SUCH_ICON")
    with pytest.raises(drawing.DrawError, match="has no property 'nope'"):
        layout.operator("neuvol.compress").nope = 1
    with pytest.raises(AttributeError):
        layout.no_such_method()


def test_panels_without_a_neural_object(blank):
    drawn = draw_panels(blank)
    assert set(drawn) == {"NEUVOL_PT_main"}  # the sub-panels poll for a neural object
    main = drawn["NEUVOL_PT_main"]
    assert ("operator", "neuvol.import_volume") in main.lines
    assert "Select a neural-volume object" in main.texts()


def test_panels_through_import_training_and_result(blank, tmp_path):
    assert bpy.ops.neuvol.import_volume(filepath=str(data_file("fuel_64x33x32_uint8.raw"))) == {"FINISHED"}
    obj = blank.active_object
    drawn = draw_panels(blank)
    assert set(drawn) == {"NEUVOL_PT_main", "NEUVOL_PT_compress", "NEUVOL_PT_look", "NEUVOL_PT_output"}
    assert ("operator", "neuvol.compress") in drawn["NEUVOL_PT_compress"].lines
    assert ("prop", "latent_coding") in drawn["NEUVOL_PT_compress"].lines
    assert ("color_ramp", "color_ramp") in drawn["NEUVOL_PT_look"].lines

    ops_compress, training, jobs = addon_module("operators.compress"), addon_module("jobs.training_process"), addon_module("jobs")
    obj.neuvol.latent_coding = "1.5"  # the panel's choice reaches the CLI (a raw source: every Blender has it)
    chosen = ops_compress.training_args(obj, str(tmp_path / "a.nvol"), ops_compress.object_settings(obj), tmp_path)[1]
    assert chosen[chosen.index("--latent-bits") + 1] == "1.5"
    obj.neuvol.latent_coding = "auto"
    work = training.TrainingJob(fake_training_command(str(tmp_path / "a.nvol"), "--epochs", "100000", "--delay", "0.01"))
    job = jobs.start(ops_compress.track(obj, work))
    try:
        while work.last_progress is None:
            work.poll()
        compress = draw_panels(blank)["NEUVOL_PT_compress"]
        assert ("operator", "neuvol.cancel_job") in compress.lines
        assert any(k == "progress" and t.startswith("epoch") for k, t in compress.lines)
        status = drawing.Layout(bpy)
        jobs.draw_status(SimpleNamespace(layout=status), blank)
        assert any(t.startswith(f"Training {obj.name}: epoch") for k, t in status.lines if k == "progress")
    finally:
        jobs.cancel(job)
        work.wait(interval=0.01)
        jobs.tick()  # what the timer does: finishes the job on the main thread
    assert job.id not in jobs.JOBS
    compress = draw_panels(blank)["NEUVOL_PT_compress"]
    assert any(t.startswith("stopped early") for t in compress.texts()), compress.texts()
    assert any(t.startswith("Ratio ") for t in compress.texts())


def test_preferences_show_the_training_python_check(blank, tmp_path):
    prefs = addon_module("package").preferences()
    training_python = addon_module("jobs.training_python")
    before = prefs.python_path
    try:
        prefs.python_path = str(tmp_path / "no-python")
        assert any("Not checked yet" in t for t in draw_preferences(blank).texts())
        assert bpy.ops.neuvol.check_training_python() == {"FINISHED"}
        training_python._checks[training_python.interpreter()].join(timeout=600)
        shown = draw_preferences(blank).texts()
        assert any(t.startswith("cannot train:") and "no such program" in t for t in shown), shown
        assert training_python.SETUP_HINT in shown
        prefs.python_path = ""  # Blender's own Python: in this test venv it has torch
        assert bpy.ops.neuvol.check_training_python() == {"FINISHED"}
        training_python._checks[training_python.interpreter()].join(timeout=600)
        shown = draw_preferences(blank).texts()
        assert any(t.startswith("Python 3.11") and "torch" in t and "numba" in t for t in shown), shown
    finally:
        prefs.python_path = before
