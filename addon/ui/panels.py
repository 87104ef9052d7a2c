"""The "Neural Volume" tab in the 3D viewport sidebar."""
from __future__ import annotations

import bpy

from .. import compat, jobs
from ..operators import tf_presets
from ..operators.import_volume import fluid_domain
from ..scene.objects import active_neural_object
from ..scene.scene_time import OFFSET_KEY
from ..scene.storage import embedded_bytes


class NEUVOL_PT_main(bpy.types.Panel):
    bl_label = "Neural Volume"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Neural Volume"

    def draw(self, context):
        layout = self.layout
        for note in compat.notes():
            layout.label(text=note, icon="INFO")
        layout.operator("neuvol.import_volume", icon="IMPORT")
        if context.active_object is not None and context.active_object.type == "VOLUME":
            layout.operator("neuvol.from_volume_object", icon="VOLUME_DATA")
        if fluid_domain(context.active_object) is not None:
            layout.operator("neuvol.from_fluid_domain", icon="MOD_FLUIDSIM")
        obj = active_neural_object(context)
        if obj is None:
            layout.label(text="Select a neural-volume object")
            return
        s = obj.neuvol
        col = layout.column(align=True)
        col.prop(s, "source_path")
        if s.source_path.lower().endswith(".vdb") and s.original is not None and s.original.type == "VOLUME":
            col.prop_search(s, "source_grid", s.original.data, "grids")
        row = col.row(align=True)
        row.enabled = s.source_path.lower().endswith(".raw")
        row.prop(s, "source_dims", text="")
        row.prop(s, "source_dtype", text="")
        if s.source_frames:
            col.label(text=f"{s.source_frame_count} frames: {s.source_frames}", icon="SEQUENCE")
        if OFFSET_KEY in obj:
            col.prop(obj, f'["{OFFSET_KEY}"]', text="Frame Offset")


class _NeuralSubPanel:
    """Sidebar sub-panels of "Neural Volume", shown while a neural-volume object is active."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Neural Volume"
    bl_parent_id = "NEUVOL_PT_main"

    @classmethod
    def poll(cls, context):
        return active_neural_object(context) is not None


class NEUVOL_PT_compress(_NeuralSubPanel, bpy.types.Panel):
    bl_label = "Compress"

    def draw(self, context):
        layout = self.layout
        obj = active_neural_object(context)
        s = obj.neuvol
        col = layout.column()
        col.use_property_split = True
        col.prop(s, "ratio")
        col.prop(s, "max_bytes")
        col.prop(s, "time_limit")
        col.prop(s, "latent_coding")
        col.prop(s, "device")
        if s.source_frames:
            col.prop(s, "keyframe_every")
            col.prop(s, "train_every")
        job = jobs.job_of(obj, "Training")
        if job is not None:
            jobs.draw_progress(layout, job)
        else:
            layout.operator("neuvol.compress", icon="PLAY", text="Train")
            if s.status:
                layout.label(text=s.status)
        if s.asset_bytes:
            box = layout.box()
            box.label(text=f"Ratio {s.achieved_ratio:.1f}  ·  {s.asset_bytes / 1024:.1f} KiB  ·  {s.psnr_db:.2f} dB")
            if s.source_frames:
                box.label(text=f"{_size(s.original_bytes)} over {s.source_frame_count} source frames")
        col = layout.column()
        col.prop(s, "asset_path")
        row = col.row()
        row.prop(s, "embed")
        data = embedded_bytes(obj)
        if data is not None:
            row.label(text=f"{len(data) / 1024:.1f} KiB embedded")
        if s.original is not None and s.asset_bytes:
            col.prop(s, "compare_original")


def _size(nbytes: float) -> str:
    return f"{nbytes / 2**20:.1f} MiB" if nbytes >= 2**20 else f"{nbytes / 1024:.1f} KiB"


class NEUVOL_PT_look(_NeuralSubPanel, bpy.types.Panel):
    bl_label = "Look"

    def draw(self, context):
        layout = self.layout
        s = active_neural_object(context).neuvol
        layout.prop(s, "show_overlay")
        if s.transfer_function is not None:
            tf_presets.draw_preset_row(layout)
            layout.template_color_ramp(s.transfer_function, "color_ramp", expand=True)
        col = layout.column()
        col.use_property_split = True
        col.prop(s, "mode")
        col.prop(s, "density_scale")
        col.prop(s, "step_size")
        if s.mode == "iso":
            col.prop(s, "iso_value")
        else:
            col.prop(s, "shading")


class NEUVOL_PT_output(_NeuralSubPanel, bpy.types.Panel):
    bl_label = "Render & Decode"

    def draw(self, context):
        layout = self.layout
        s = active_neural_object(context).neuvol
        obj = active_neural_object(context)
        layout.prop(s, "final_render")
        if s.final_render == "native":
            layout.prop(context.scene.neuvol, "native_cache_mb")
        layout.prop(context.scene.neuvol, "exr_path")
        job = jobs.job_of(obj, "Rendering")
        if job is not None:
            jobs.draw_progress(layout, job)
        else:
            layout.operator("neuvol.render", icon="RENDER_STILL", text="Render Neural Volume")
        layout.prop(s, "decode_resolution")
        job = jobs.job_of(obj, "Decoding")
        if job is not None:
            jobs.draw_progress(layout, job)
        else:
            layout.operator("neuvol.decode_to_volume", icon="VOLUME_DATA", text="Decode to Volume")


CLASSES = (NEUVOL_PT_main, NEUVOL_PT_compress, NEUVOL_PT_look, NEUVOL_PT_output)
