"""Render Neural Volume: the active neural volume from the scene camera into a Blender Image.

The image holds the renderer's premultiplied linear RGBA (row 0 at the top, flipped into
Blender's bottom-up pixel order); optionally an EXR with RGBA and depth (Z) is written too, and
the image is composited over the regular render result (`compositing.py`).
"""
from __future__ import annotations

import bpy
import numpy as np

from .compositing import composite_over_render
from .look import object_box, render_settings, scene_camera, transfer_function
from .objects import active_neural_object
from .compat import BLEND_RELATIVE
from .reporting import reports_errors
from .storage import has_asset, load_object_asset

IMAGE_NAME = "Neural Volume Render"


def store_image(rgba: np.ndarray, name: str = IMAGE_NAME):
    """Put a (H, W, 4) premultiplied float image into a float Blender Image (created or resized)."""
    height, width = rgba.shape[:2]
    image = bpy.data.images.get(name)
    if image is None or image.size[0] != width or image.size[1] != height or not image.is_float:
        if image is not None:
            bpy.data.images.remove(image)
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    image.alpha_mode = "PREMUL"
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
    image.update()
    return image


class NEUVOL_OT_render(bpy.types.Operator):
    """Render the active neural volume from the scene camera at the scene resolution"""

    bl_idname = "neuvol.render"
    bl_label = "Render Neural Volume"
    bl_options = {"REGISTER"}

    filepath: bpy.props.StringProperty(name="EXR", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                       description="Also write RGBA + depth to this EXR; empty = the scene's setting")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        return obj is not None and context.scene.camera is not None and has_asset(obj)

    @reports_errors
    def execute(self, context):
        from .frames import object_time
        from ..core.image_io import save_exr
        from .renderers import asset_renderer

        obj = active_neural_object(context)
        scene = context.scene
        asset = load_object_asset(obj)
        camera = scene_camera(scene, context.evaluated_depsgraph_get())
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            renderer = asset_renderer(asset, "render")
            result = renderer.render(camera, transfer_function(obj), render_settings(obj), object_box(obj),
                                     object_time(obj, scene),
                                     progress=lambda _r, fraction: wm.progress_update(int(100 * fraction)) or True)
        finally:
            wm.progress_end()
        image = store_image(result.rgba)
        path = self.filepath or scene.neuvol.exr_path
        message = (f"Rendered {obj.name} into image '{image.name}' ({camera.width}x{camera.height}, "
                   f"{result.seconds:.1f} s on the {renderer.backend.upper()})")
        if path:
            path = bpy.path.abspath(path)
            save_exr(path, result.rgba, result.depth)
            message += f", {path}"
        if scene.neuvol.composite:
            composite_over_render(scene, image)
            message += ", composited over the render result"
        self.report({"INFO"}, message)
        return {"FINISHED"}


CLASSES = (NEUVOL_OT_render,)
