"""Decode to Volume: write the asset out as a VDB and show it as a native Volume object, so
Cycles and EEVEE render it with the scene's lighting.

The grid `density` holds the normalised density (0 = data min, 1 = data max), which is what a
Principled Volume's density expects; its transform fills the normalised box, and the object sits
under the neural-volume Empty with the cube mapping, so it lines up at any decode resolution.
"""
from __future__ import annotations

import os

import bpy

from .objects import active_neural_object, native_volume_object
from .package import user_dir
from .placement import unit_index_to_world
from .properties import BLEND_RELATIVE
from .reporting import reports_errors
from .storage import has_asset, load_object_asset


def decoded_path(obj) -> str:
    name = bpy.path.clean_name(obj.name) + "_decoded.vdb"
    if bpy.data.filepath:
        return os.path.join(os.path.dirname(bpy.data.filepath), name)
    return str(user_dir("cache") / name)


def volume_material(name: str):
    material = bpy.data.materials.get(name)
    if material is None:
        material = bpy.data.materials.new(name)
        if bpy.app.version < (5, 0, 0):  # 5.0 materials always have nodes (and deprecate the flag)
            material.use_nodes = True
        nodes = material.node_tree.nodes
        for node in list(nodes):
            nodes.remove(node)
        shader = nodes.new("ShaderNodeVolumePrincipled")
        output = nodes.new("ShaderNodeOutputMaterial")
        material.node_tree.links.new(shader.outputs["Volume"], output.inputs["Volume"])
    return material


class NEUVOL_OT_decode_to_volume(bpy.types.Operator):
    """Decode the active neural volume into a VDB and load it as a native Volume object"""

    bl_idname = "neuvol.decode_to_volume"
    bl_label = "Decode to Volume"
    bl_options = {"REGISTER", "UNDO"}

    resolution: bpy.props.IntVectorProperty(name="Resolution", size=3, min=0, default=(0, 0, 0),
                                            description="Voxels in x, y, z; 0 = the object's setting (else the source's)")
    filepath: bpy.props.StringProperty(name="VDB", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                       description="Where to write the VDB; empty = next to the .blend")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        return obj is not None and has_asset(obj)

    @reports_errors
    def execute(self, context):
        from ..core.evaluator import decode_normalised
        from ..core.volume import Volume
        from ..core.volume_io import write_volume

        obj = active_neural_object(context)
        asset = load_object_asset(obj)
        dims = tuple(self.resolution) if all(self.resolution) else (
            tuple(obj.neuvol.decode_resolution) if all(obj.neuvol.decode_resolution) else tuple(asset.dims))
        data = decode_normalised(asset, dims)
        path = bpy.path.abspath(self.filepath) if self.filepath else decoded_path(obj)
        write_volume(path, Volume(data, index_to_world=unit_index_to_world(dims), grid_name="density"),
                     grid_name="density")
        stored = bpy.path.relpath(path) if bpy.data.filepath else path
        decoded = obj.neuvol.decoded
        if decoded is not None and decoded.type == "VOLUME":
            decoded.data.filepath = stored
            decoded.data.grids.load()
        else:
            decoded = native_volume_object(context, f"{obj.name} decoded", stored, obj, in_unit_box=True)
            decoded.data.materials.append(volume_material("Neural Volume Decoded"))
            obj.neuvol.decoded = decoded
        self.report({"INFO"}, f"Decoded {obj.name} at {dims[0]}x{dims[1]}x{dims[2]} into {path}")
        return {"FINISHED"}


CLASSES = (NEUVOL_OT_decode_to_volume,)
