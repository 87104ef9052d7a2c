"""Render Neural Volume: the active neural volume from the scene camera into a Blender Image.

The image holds the renderer's premultiplied linear RGBA (row 0 at the top, flipped into
Blender's bottom-up pixel order); optionally an EXR with RGBA and depth (Z) is written too. (A
regular render, F12 or `blender -b`, puts neural volumes into its frames itself:
`addon/render/final.py`.)
"""
from __future__ import annotations

import bpy

from ...core.render.image_files import save_exr
from .. import jobs
from ..compat import BLEND_RELATIVE
from ..jobs.worker import WorkerJob
from ..render.images import store_image
from ..render.inputs import object_box, render_settings, scene_camera, transfer_function
from ..render.renderer_cache import asset_renderer
from ..reporting import reports_errors
from ..scene.objects import active_neural_object
from ..scene.scene_time import object_time
from ..scene.storage import has_asset, load_object_asset


def render_job(context, obj, path: str) -> jobs.Job:
    """The scene camera's view of `obj`, rendered on a worker thread (Esc or Cancel stops it and
    nothing is stored), or at once on Blender's GPU module (it draws on the main thread only;
    the frame takes milliseconds there); the image and EXR are made when it is done."""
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
        return jobs.run(render_job(context, obj, bpy.path.abspath(path) if path else ""), self, context)


CLASSES = (NEUVOL_OT_render,)
