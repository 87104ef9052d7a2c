"""The Blender objects of a neural volume: which objects are one (`is_neural`), and creating the
Empty that carries it, the native Volume objects that show the original and the decoded grid,
and its transfer-function texture."""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .placement import UNIT_TO_CUBE, object_matrix
from .sequences import native_timing


def is_neural(obj) -> bool:
    """Whether `obj` carries a neural volume (an Empty whose `neuvol.is_neural` is set; objects of
    a file opened without the extension have no `neuvol` at all)."""
    settings = getattr(obj, "neuvol", None)
    return settings is not None and settings.is_neural


def link(context, obj) -> None:
    collection = context.collection if context.collection is not None else context.scene.collection
    collection.objects.link(obj)


def create_neural_object(context, name: str, normalised_to_world: np.ndarray):
    """An Empty drawn as the volume's box, active and selected, with a default transfer function."""
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = "CUBE"
    obj.empty_display_size = 1.0
    obj.matrix_world = Matrix(object_matrix(normalised_to_world).tolist())
    obj.neuvol.is_neural = True
    obj.neuvol.transfer_function = default_transfer_function(name)
    link(context, obj)
    for other in context.view_layer.objects:
        other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    return obj


def default_transfer_function(name: str):
    """A BLEND texture whose color ramp is the TF: transparent black to opaque white."""
    tex = bpy.data.textures.new(f"{name} TF", "BLEND")
    tex.use_color_ramp = True
    ramp = tex.color_ramp
    ramp.elements[0].position = 0.0
    ramp.elements[0].color = (0.0, 0.0, 0.0, 0.0)
    ramp.elements[1].position = 1.0
    ramp.elements[1].color = (1.0, 1.0, 1.0, 1.0)
    return tex


def native_volume_object(context, name: str, vdb_path: str, parent, in_unit_box: bool):
    """A native Volume object showing `vdb_path`, parented to the neural-volume Empty.

    in_unit_box: the VDB's transform maps into the normalised box [0, 1]^3 (files we write); else
    the VDB carries world coordinates (the user's own file) and keeps them at creation time.
    """
    volume = bpy.data.volumes.new(name)
    volume.filepath = vdb_path
    obj = bpy.data.objects.new(name, volume)
    home = next((c for c in parent.users_collection if c.library is None), None)
    if home is not None:  # beside the Empty: instancing its collection instances the Volume with it
        home.objects.link(obj)
    else:
        link(context, obj)
    obj.parent = parent
    if in_unit_box:
        obj.matrix_parent_inverse = Matrix.Identity(4)
        obj.matrix_basis = Matrix(UNIT_TO_CUBE.tolist())
    else:
        obj.matrix_parent_inverse = parent.matrix_world.inverted()
        obj.matrix_basis = Matrix.Identity(4)
    return obj


def play_as_sequence(volume, first: int, last: int, offset: float) -> None:
    """Make a native Volume play the files first..last of its filepath's sequence the way a neural
    object with this neuvol_frame_offset plays its source frames (Extend: the ends hold)."""
    volume.is_sequence = True
    volume.frame_start, volume.frame_offset, volume.frame_duration = native_timing(first, last, offset)
    volume.sequence_mode = "EXTEND"


def active_neural_object(context):
    """The active object if it is a neural volume (its children are accepted too)."""
    obj = context.active_object
    while obj is not None and not is_neural(obj):
        obj = obj.parent
    return obj


def not_editable(obj) -> str | None:
    """Why an operator may not change the data-block `obj` (linked or overridden from a library),
    else None."""
    if obj.library is not None:
        return f"{obj.name} is linked from {obj.library.filepath}: make it local to change it"
    if obj.override_library is not None:
        return f"{obj.name} is a library override: make it local to change it"
    return None


STASHED_PATH = "neuvol_stashed_filepath"
"""ID property on an excluded original's Volume data: its file path while the original does not render."""


def show_original(obj, show: bool) -> None:
    """Exactly one of the neural object and its original renders: the original (shown in the
    viewport and in renders) to compare with, or the neural object.

    While the original does not render its Volume data lets go of its file (kept in STASHED_PATH),
    so what packs a .blend for a farm (Blender Asset Tracer, Flamenco) does not ship the
    uncompressed cache that the asset replaced; showing the original puts the path back."""
    original = obj.neuvol.original
    if original is None:
        return
    original.hide_render = not show
    original.hide_viewport = not show
    obj.hide_render = show
    data = original.data if original.type == "VOLUME" else None
    if data is None or data.library is not None:
        return
    if show and STASHED_PATH in data:
        data.filepath = data[STASHED_PATH]
        del data[STASHED_PATH]
    elif not show and data.filepath:
        data[STASHED_PATH] = data.filepath
        data.filepath = ""
