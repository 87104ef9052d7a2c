"""Add-on preferences: which Python trains (and what it can do), and where neural volumes are
rendered (core/backends' rule for auto: CUDA when usable, else Blender's GPU module when it is a
hardware GPU, else the CPU)."""
from __future__ import annotations

import bpy

from ..core import backends
from ..core.util.choices import items
from . import compat
from .jobs import training_python
from .package import ROOT_PACKAGE
from .reporting import redraw
from .render import glsl_backend
from .scene.storage import EMBED_MAX_KB


class NeuvolPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    python_path: bpy.props.StringProperty(
        name="Training Python",
        description="Python 3.11 with torch and numpy that runs training (numba comes from the "
                    "extension); empty: Blender's own Python",
        subtype="FILE_PATH",
    )
    render_device: bpy.props.EnumProperty(
        name="Render Device",
        description="Where the viewport preview, Render Neural Volume and Decode to Volume evaluate the network",
        items=items(backends.device_choices(glsl_backend.BACKEND, checks=False)),
        default="auto",
    )

    keep_rendering_on_errors: bpy.props.BoolProperty(
        name="Background Renders: Go On Without Failed Volumes", default=False,
        description="In blender -b, render frames without a neural volume that cannot be rendered (its "
                    "message is still printed) instead of stopping with exit status 1")
    embed_max_kb: bpy.props.IntProperty(
        name="Embed Assets Up To", default=EMBED_MAX_KB, min=0, subtype="UNSIGNED",
        description="Kibibytes: a trained asset this size or smaller is kept inside the .blend too, so the "
                    "file renders anywhere on its own (and packs with it); larger ones stay external only")

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.prop(self, "python_path")
        python = training_python.interpreter()
        row = col.row()
        row.operator("neuvol.check_training_python", icon="FILE_REFRESH")
        report = training_python.last_report(python)
        if training_python.checking(python):
            row.label(text=f"Checking {python} ...", icon="SORTTIME")
        elif report is None:
            row.label(text="Not checked yet (Train checks it too)", icon="QUESTION")
        else:
            row.label(text=report.summary(), icon="CHECKMARK" if report.can_train else "ERROR")
            if not report.can_train:
                col.label(text=training_python.SETUP_HINT, icon="INFO")
        layout.prop(self, "render_device")
        layout.prop(self, "embed_max_kb")
        layout.prop(self, "keep_rendering_on_errors")
        for note in compat.notes():
            layout.label(text=note, icon="INFO")


class NEUVOL_OT_check_training_python(bpy.types.Operator):
    """Ask the Training Python what it can do (torch, CUDA, numba), without blocking Blender"""

    bl_idname = "neuvol.check_training_python"
    bl_label = "Check Training Python"

    def execute(self, context):
        python = training_python.interpreter()
        training_python.start_check(python, training_python.handed_modules())

        def redraw_until_done():
            redraw("PREFERENCES")
            return 0.5 if training_python.checking(python) else None

        bpy.app.timers.register(redraw_until_done, first_interval=0.5)
        return {"FINISHED"}


CLASSES = (NeuvolPreferences, NEUVOL_OT_check_training_python)
