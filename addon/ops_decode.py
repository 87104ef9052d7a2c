"""Decode to Volume: write the asset out as a VDB (a sequence asset: one VDB per source frame) and
show it as a native Volume object, so Cycles and EEVEE render it with the scene's lighting.

The grid `density` holds the normalised density (0 = data min, 1 = data max), which is what a
Principled Volume's density expects; its transform fills the normalised box, and the object sits
under the neural-volume Empty with the cube mapping, so it lines up at any decode resolution.
A sequence becomes a native Volume sequence (`name_####.vdb`, every whole frame from the first
to the last keyframe) timed so that each scene frame shows the frame the neural object shows.
"""
from __future__ import annotations

import os

import bpy

from .frames import OFFSET_KEY, whole_frames
from .objects import active_neural_object, native_volume_object, play_as_sequence
from .package import user_dir
from .placement import unit_index_to_world
from .compat import BLEND_RELATIVE
from .renderers import point_sampler
from .reporting import reports_errors
from .sequences import plays_natively
from .storage import has_asset, load_object_asset


def decoded_path(obj, sequence: bool = False) -> str:
    """Next to the .blend (else in the user cache); a sequence in a folder of its own."""
    name = bpy.path.clean_name(obj.name) + "_decoded"
    base = os.path.dirname(bpy.data.filepath) if bpy.data.filepath else str(user_dir("cache"))
    if sequence:
        return os.path.join(base, name, name + "_####.vdb")
    return os.path.join(base, name + ".vdb")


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
                                       description="Where to write the VDB (a sequence: a pattern like "
                                                   "name_####.vdb); empty = next to the .blend")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        return obj is not None and has_asset(obj)

    @reports_errors
    def execute(self, context):
        obj = active_neural_object(context)
        asset = load_object_asset(obj)
        dims = tuple(self.resolution) if all(self.resolution) else (
            tuple(obj.neuvol.decode_resolution) if all(obj.neuvol.decode_resolution) else tuple(asset.dims))
        if len(asset.keyframes) > 1:
            path, frames = self._write_sequence(context, obj, asset, dims)
        else:
            from ..core.decode_io import write_decoded

            path, frames = bpy.path.abspath(self.filepath) if self.filepath else decoded_path(obj), None
            sampler = point_sampler(asset)
            try:
                write_decoded(asset, [(path, None)], dims, normalised=True, index_to_world=unit_index_to_world(dims),
                              sampler=sampler)
            finally:
                sampler.close()
        decoded = self._show(context, obj, path)
        if frames is not None:
            play_as_sequence(decoded.data, frames[0], frames[-1], float(obj.get(OFFSET_KEY, 0.0)))
        else:
            decoded.data.is_sequence = False
        decoded.data.grids.load()
        what = f"{len(frames)} frames " if frames is not None else ""
        self.report({"INFO"}, f"Decoded {obj.name}: {what}{dims[0]}x{dims[1]}x{dims[2]} into {path}")
        return {"FINISHED"}

    def _write_sequence(self, context, obj, asset, dims) -> tuple[str, list[int]]:
        """One VDB per whole source frame; returns the first file and the frame numbers."""
        from ..core.decode_io import write_decoded
        from ..core.errors import NeuvolError
        from ..core.sequence_io import parse_pattern

        text = bpy.path.abspath(self.filepath) if self.filepath else decoded_path(obj, sequence=True)
        pattern = parse_pattern(text)
        if not plays_natively(pattern):
            raise NeuvolError(f"{text}: Blender plays a VDB sequence only with the frame number right before "
                              f"the extension (name_####.vdb)")
        if not self.filepath:
            os.makedirs(os.path.dirname(text), exist_ok=True)
        frames = whole_frames(asset)
        outputs = [(pattern.path(n), float(n)) for n in frames]
        wm = context.window_manager
        wm.progress_begin(0, len(frames))
        sampler = point_sampler(asset)
        try:
            write_decoded(asset, outputs, dims, normalised=True, index_to_world=unit_index_to_world(dims),
                          sampler=sampler, progress=lambda done, total: wm.progress_update(done))
        finally:
            sampler.close()
            wm.progress_end()
        return str(outputs[0][0]), frames

    def _show(self, context, obj, path: str):
        """The object's decoded Volume object, made on first use, now reading `path`."""
        stored = bpy.path.relpath(path) if bpy.data.filepath else path
        decoded = obj.neuvol.decoded
        if decoded is not None and decoded.type == "VOLUME":
            decoded.data.filepath = stored
        else:
            decoded = native_volume_object(context, f"{obj.name} decoded", stored, obj, in_unit_box=True)
            decoded.data.materials.append(volume_material("Neural Volume Decoded"))
            obj.neuvol.decoded = decoded
        return decoded


CLASSES = (NEUVOL_OT_decode_to_volume,)
