"""Transfer-function presets in the Look panel, the way Blender offers presets: a menu of the
ones the core ships (bone, fire, smoke, grayscale: the same files `neuvol render --tf` takes)
and the artist's own, with + to save the current ramp and - to remove one.

A preset is core's transfer-function JSON (`core/render/transfer.py`); the artist's live in Blender's
user presets folder (`presets/neuvol_transfer_functions`), so they are kept across versions
like every other preset and can be used on the command line too.
"""
from __future__ import annotations

import re
from pathlib import Path

import bpy
import numpy as np

from ...core.errors import NeuvolError
from ...core.render.transfer import TransferFunction, load_tf, presets as shipped_presets, save_tf
from ..render import viewport
from ..render.inputs import tf_points
from ..scene.objects import active_neural_object, not_editable

SUBDIR = "presets/neuvol_transfer_functions"


def user_folder(create: bool = False) -> Path:
    return Path(bpy.utils.user_resource("SCRIPTS", path=SUBDIR, create=create))


def presets() -> dict[str, Path]:
    """Name -> file: the shipped presets, then the artist's (which may shadow a shipped name)."""
    found = shipped_presets()
    folder = user_folder()
    if folder.is_dir():
        found.update({p.stem: p for p in sorted(folder.glob("*.json"))})
    return found


MAX_STOPS = 32  # a Blender color ramp holds at most 32 elements


def _at_most(points: np.ndarray, n: int = MAX_STOPS) -> np.ndarray:
    """The curve resampled at n positions when it has more control points than a ramp can hold."""
    if len(points) <= n:
        return points
    xs = np.linspace(points[0][0], points[-1][0], n)
    return np.column_stack([xs, TransferFunction(points).evaluate(xs)])


def apply_points(texture, points: np.ndarray) -> None:
    """Set a BLEND texture's color ramp to piecewise-linear control points [x, r, g, b, a]
    (resampled to the ramp's 32 elements when there are more)."""
    points = _at_most(np.asarray(points, dtype=np.float64))
    texture.use_color_ramp = True
    ramp = texture.color_ramp
    ramp.interpolation = "LINEAR"
    ramp.color_mode = "RGB"
    elements = ramp.elements
    while len(elements) > 1:
        elements.remove(elements[-1])
    elements[0].position = float(points[0][0])
    elements[0].color = tuple(float(v) for v in points[0][1:])
    for row in points[1:]:
        element = elements.new(float(row[0]))
        element.color = tuple(float(v) for v in row[1:])


def _ramp_points(texture) -> np.ndarray:
    """A linear ramp's own control points (what a preset stores), else its 256-sample curve."""
    ramp = texture.color_ramp
    positions = [e.position for e in ramp.elements]
    if ramp.interpolation == "LINEAR" and len(set(positions)) == len(positions):
        return np.array([[e.position, *e.color] for e in ramp.elements], dtype=np.float64)
    return tf_points(texture, resolution=MAX_STOPS)


class NEUVOL_OT_tf_preset_apply(bpy.types.Operator):
    """Give the active neural volume's transfer function this preset's colours and opacities"""

    bl_idname = "neuvol.tf_preset_apply"
    bl_label = "Apply Transfer Function Preset"
    bl_options = {"REGISTER", "UNDO"}

    name: bpy.props.StringProperty(name="Preset", description="Name of the preset")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        if obj is None or obj.neuvol.transfer_function is None:
            return False
        why = not_editable(obj) or not_editable(obj.neuvol.transfer_function)
        if why:
            cls.poll_message_set(why)
            return False
        return True

    def execute(self, context):
        path = presets().get(self.name)
        if path is None:
            self.report({"ERROR"}, f"no transfer function preset named {self.name!r}")
            return {"CANCELLED"}
        try:
            tf = load_tf(path)
        except NeuvolError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        obj = active_neural_object(context)
        apply_points(obj.neuvol.transfer_function, tf.points)
        obj.neuvol.density_scale = tf.opacity_scale
        viewport.invalidate()
        return {"FINISHED"}


class NEUVOL_OT_tf_preset_add(bpy.types.Operator):
    """Save the active neural volume's transfer function as a preset"""

    bl_idname = "neuvol.tf_preset_add"
    bl_label = "Add Transfer Function Preset"

    name: bpy.props.StringProperty(name="Name", default="", description="Name of the new preset")

    @classmethod
    def poll(cls, context):
        return NEUVOL_OT_tf_preset_apply.poll(context)

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        name = re.sub(r"[^\w\- ]", "", self.name).strip()
        if not name:
            self.report({"ERROR"}, "a preset needs a name")
            return {"CANCELLED"}
        obj = active_neural_object(context)
        points = _ramp_points(obj.neuvol.transfer_function)
        folder = user_folder(create=True)
        path = folder / f"{name}.json"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            save_tf(path, TransferFunction(points, opacity_scale=obj.neuvol.density_scale, name=name))
        except (NeuvolError, OSError) as err:
            self.report({"ERROR"}, f"{path}: {err.strerror}" if isinstance(err, OSError) else str(err))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Saved transfer function preset {name!r} ({path})")
        return {"FINISHED"}


class NEUVOL_OT_tf_preset_remove(bpy.types.Operator):
    """Remove one of your transfer function presets (the shipped ones stay)"""

    bl_idname = "neuvol.tf_preset_remove"
    bl_label = "Remove Transfer Function Preset"

    name: bpy.props.StringProperty(name="Preset", description="Name of the preset to remove")

    def execute(self, context):
        path = user_folder() / f"{self.name}.json"
        if not path.is_file():
            self.report({"ERROR"}, f"{self.name!r} is not one of your presets")
            return {"CANCELLED"}
        path.unlink()
        return {"FINISHED"}


class NEUVOL_MT_tf_presets(bpy.types.Menu):
    bl_label = "Transfer Function Presets"
    bl_description = "Colours and opacities for the neural volume: the shipped presets and your own"

    def draw(self, context):
        layout = self.layout
        mine = user_folder()
        for name, path in presets().items():
            row = layout.row(align=True)
            row.operator(NEUVOL_OT_tf_preset_apply.bl_idname, text=name).name = name
            if path.parent == mine:
                row.operator(NEUVOL_OT_tf_preset_remove.bl_idname, text="", icon="REMOVE").name = name


def draw_preset_row(layout) -> None:
    """The Look panel's preset line: the menu and +."""
    row = layout.row(align=True)
    row.menu(NEUVOL_MT_tf_presets.__name__, text="Presets", icon="PRESET")
    row.operator(NEUVOL_OT_tf_preset_add.bl_idname, text="", icon="ADD")


CLASSES = (NEUVOL_OT_tf_preset_apply, NEUVOL_OT_tf_preset_add, NEUVOL_OT_tf_preset_remove, NEUVOL_MT_tf_presets)
