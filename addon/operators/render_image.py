"""Render Neural Volume: the active neural volume from the scene camera into a Blender Image.

The image holds the renderer's premultiplied linear RGBA (row 0 at the top, flipped into
Blender's bottom-up pixel order); optionally an EXR with RGBA and depth (Z) is written too. (A
regular render, F12 or `blender -b`, puts neural volumes into its frames itself:
`addon/render/final.py`.)
"""
from __future__ import annotations

import bpy
import numpy as np

from .. import jobs
from ..compat import BLEND_RELATIVE
from ..jobs.worker import WorkerJob
from ..render.inputs import object_box, render_settings, scene_camera, transfer_function
from ..reporting import reports_errors
from ..scene.objects import active_neural_object
from ..scene.storage import has_asset, load_object_asset

IMAGE_NAME = "Neural Volume Render"


def store_image(rgba: np.ndarray, name: str = IMAGE_NAME, pack: bool = True, data: bool = False):
    """Put a (H, W, 4) premultiplied float image into a float Blender Image (created or resized).
    pack: into the .blend as EXR (a generated image is not saved, so after reopening the file it
    would be black; packed as PNG it would lose the float values), with a fake user. data: values, not colours
    (Non-Color, no alpha: a depth image)."""
    height, width = rgba.shape[:2]
    image = bpy.data.images.get(name)
    if image is None or image.size[0] != width or image.size[1] != height or not image.is_float:
        if image is not None:
            bpy.data.images.remove(image)
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    image.alpha_mode = "NONE" if data else "PREMUL"
    if data:
        image.colorspace_settings.is_data = True
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
    image.update()
    if pack:  # and kept when the file is saved, though nothing in it uses the image
        image.file_format = "OPEN_EXR"
        image.pack()
        image.use_fake_user = True
    return image


def render_job(context, obj, path: str) -> jobs.Job:
    """The scene camera's view of `obj`, rendered on a worker thread (Esc or Cancel stops it and
    nothing is stored), or at once on Blender's GPU module (it draws on the main thread only;
    the frame takes milliseconds there); the image and EXR are made when it is done."""
    from ...core.render.image_files import save_exr
    from ..render.frame_sync import object_time
    from ..render.renderer_cache import asset_renderer

    scene = context.scene
    asset = load_object_asset(obj)
    camera = scene_camera(scene, context.evaluated_depsgraph_get())
    tf, settings, box, time = transfer_function(obj), render_settings(obj), object_box(obj), object_time(obj, scene)
    renderer = asset_renderer(asset, "render")

    def work(job):
        def progress(_result, fraction) -> bool:
            job.report(fraction, f"{int(100 * fraction)} %")
            return not job.cancelled

        result = renderer.render(camera, tf, settings, box, time, progress=progress)
        job.check()
        if path:
            save_exr(path, result.rgba, result.depth)
        return result

    def finish(job, obj) -> str:
        result = job.work.result
        image = store_image(result.rgba)
        return (f"Rendered {job.label} into image '{image.name}' ({camera.width}x{camera.height}, "
                f"{result.seconds:.1f} s on the {renderer.backend.upper()})" + (f", {path}" if path else ""))

    return jobs.Job("Rendering", obj.name, WorkerJob(work, inline=renderer.main_thread), finish=finish,
                    object_uid=obj.session_uid)


class NEUVOL_OT_render(bpy.types.Operator):
    """Render the active neural volume from the scene camera at the scene resolution"""

    bl_idname = "neuvol.render"
    bl_label = "Render Neural Volume"
    bl_options = {"REGISTER"}

    filepath: bpy.props.StringProperty(name="EXR", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                       description="Also write RGBA + depth to this EXR; empty = the scene's setting")
    wait: bpy.props.BoolProperty(name="Wait", default=True, options={"HIDDEN", "SKIP_SAVE"},
                                 description="Block until the image is rendered (scripts); from the UI it renders "
                                             "in the background")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        if obj is None or context.scene.camera is None or not has_asset(obj):
            return False
        if jobs.job_of(obj, "Rendering") is not None:
            cls.poll_message_set(f"{obj.name} is being rendered")
            return False
        return True

    def invoke(self, context, event):
        self.wait = False
        return self.execute(context)

    @reports_errors
    def execute(self, context):
        obj = active_neural_object(context)
        path = self.filepath or context.scene.neuvol.exr_path
        job = render_job(context, obj, bpy.path.abspath(path) if path else "")
        if self.wait:
            self.report({"INFO"}, jobs.run_blocking(job))
        else:
            jobs.start(job)
            jobs.watch(context)
        return {"FINISHED"}


CLASSES = (NEUVOL_OT_render,)
