"""Render Neural Volume: the active neural volume from the scene camera into a Blender Image.

The image holds the renderer's premultiplied linear RGBA (row 0 at the top, flipped into
Blender's bottom-up pixel order); optionally an EXR with RGBA and depth (Z) is written too, and
the image is composited over the regular render result (`compositing.py`).
"""
from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

from .compositing import composite_over_render
from .look import object_box, render_settings, scene_camera, transfer_function
from .objects import active_neural_object
from .properties import BLEND_RELATIVE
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


def write_exr(path: str, rgba: np.ndarray, depth: np.ndarray) -> None:
    """RGBA + Z (float32, premultiplied) through the OpenImageIO that Blender bundles, else the
    OpenEXR module core.image_io uses; written to a temporary file and moved into place."""
    from ..core.errors import NeuvolError

    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise NeuvolError(f"{path}: folder {folder} does not exist")
    getattr(bpy.utils, "expose_bundled_modules", lambda: None)()  # bpy module: put OIIO on sys.path
    try:
        import OpenImageIO as oiio
    except ImportError:
        from ..core.image_io import save_exr

        save_exr(path, rgba, depth)
        return
    height, width = rgba.shape[:2]
    spec = oiio.ImageSpec(width, height, 5, "float")
    spec.channelnames = ("R", "G", "B", "A", "Z")
    spec.alpha_channel, spec.z_channel = 3, 4
    spec.attribute("compression", "zip")
    pixels = np.dstack([rgba, depth]).astype(np.float32)
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tmp.exr", dir=folder)
    os.close(fd)
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec) or not out.write_image(pixels) or not out.close():
            raise NeuvolError(f"{path}: cannot write EXR ({oiio.geterror() if out is None else out.geterror()})")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
            write_exr(path, result.rgba, result.depth)
            message += f", {path}"
        if scene.neuvol.composite:
            composite_over_render(scene, image)
            message += ", composited over the render result"
        self.report({"INFO"}, message)
        return {"FINISHED"}


CLASSES = (NEUVOL_OT_render,)
