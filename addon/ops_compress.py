"""Compress: train the active neural volume's asset in a separate process.

From a script (`execute`) it blocks until the process is done; from the UI (`invoke`) it runs
modal, polling the process on a timer so Blender stays responsive, with progress in the panel and
the status bar; Esc or the Cancel button asks the process to stop early and keep its best model.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import bpy

from . import training_python
from .objects import active_neural_object
from .package import ROOT_DIR, ROOT_PACKAGE, user_dir
from .reporting import reports_errors
from .storage import asset_file, default_asset_path, forget_cached, sync_embedding
from .training import TrainingError, TrainingJob, cli_command, compress_args, format_seconds
from .training_input import TrainingInput, training_input

# Running jobs by object name: what the Cancel button, the status bar and unregister reach.
JOBS: dict[str, TrainingJob] = {}


def training_args(obj, output: str, ratio: float, time_limit: float, device: str, max_bytes: int,
                  folder: Path) -> tuple[TrainingInput, list[str]]:
    """The training source (hand-over files planned in `folder`) and the CLI arguments for it."""
    source = training_input(obj, folder)
    args = compress_args(source.source, output, ratio, time_limit, device, max_bytes=max_bytes, shape=source.shape,
                         dtype=source.dtype, frames=source.frames, keyframe_every=obj.neuvol.keyframe_every,
                         train_every=obj.neuvol.train_every)
    return source, args


def start_job(obj, ratio: float, time_limit: float, device: str, max_bytes: int) -> tuple[TrainingJob, str]:
    """Start training `obj`'s asset. The job first checks the Training Python and writes the
    hand-over files on its worker thread, then runs the CLI there."""
    from ..core.errors import NeuvolError

    if not obj.neuvol.asset_path:
        obj.neuvol.asset_path = default_asset_path(obj)
    output = str(asset_file(obj))
    folder = Path(tempfile.mkdtemp(prefix=f"{bpy.path.clean_name(obj.name)}-", dir=user_dir("training")))
    try:
        source, args = training_args(obj, output, ratio, time_limit, device, max_bytes, folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    python, handed = training_python.interpreter(), training_python.handed_modules()

    def prepare(should_stop) -> None:
        report = training_python.check(python, handed)
        if not report.can_train:
            raise NeuvolError(f"Training Python {python}: {report.summary()}. {training_python.SETUP_HINT}")
        source.write_handover(should_stop)

    Path(output).parent.mkdir(parents=True, exist_ok=True)
    job = TrainingJob(cli_command(python, ROOT_DIR, args, ROOT_PACKAGE, handed), env=dict(os.environ),
                      prepare=prepare, cleanup=lambda: shutil.rmtree(folder, ignore_errors=True)).start()
    JOBS[obj.name] = job
    s = obj.neuvol
    s.training, s.progress, s.status = True, 0.0, job.status
    return job, output


def show_progress(obj, job: TrainingJob) -> None:
    obj.neuvol.progress = job.fraction
    obj.neuvol.status = job.status


def finish_job(obj, job: TrainingJob) -> None:
    """Record the result on the object (stats, embedded copy) and hide the original."""
    JOBS.pop(obj.name, None)
    job.close()
    s = obj.neuvol
    s.training = False
    if job.error is not None:
        s.status = f"failed: {job.error}"
        return
    result = job.result
    s.progress = 1.0
    s.psnr_db = float(result.get("psnr_db", 0.0))
    s.achieved_ratio = float(result.get("ratio", 0.0))
    s.asset_bytes = int(result.get("asset_bytes", 0))
    s.original_bytes = float(result.get("original_bytes", s.original_bytes))
    s.train_seconds = float(result.get("train_seconds", 0.0))
    frames = f" over {result['frames']} frames ({len(result.get('keyframes', []))} keyframes)" if result.get("frames") else ""
    s.status = (f"{'stopped early' if job.cancelled else 'done'}: {s.psnr_db:.2f} dB{frames}, ratio {s.achieved_ratio:.1f}, "
                f"{s.asset_bytes} bytes in {format_seconds(s.train_seconds)}")
    sync_embedding(obj)
    forget_cached(obj)
    if s.original is not None:
        s.original.hide_render = True
        s.original.hide_viewport = True


def _redraw_all(context) -> None:
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type in {"VIEW_3D", "PROPERTIES", "STATUSBAR"}:
                area.tag_redraw()


class NEUVOL_OT_compress(bpy.types.Operator):
    """Train a compact neural asset for the active neural volume (in a separate process)"""

    bl_idname = "neuvol.compress"
    bl_label = "Compress"
    bl_options = {"REGISTER"}

    ratio: bpy.props.FloatProperty(name="Ratio", default=0.0, min=0.0,
                                   description="Target compression ratio; 0 = the object's setting")
    time_limit: bpy.props.FloatProperty(name="Time Limit", default=0.0, min=0.0,
                                        description="Training seconds; 0 = the object's setting")
    max_bytes: bpy.props.IntProperty(name="Max Bytes", default=-1, min=-1,
                                     description="Upper bound on the asset size; -1 = the object's setting, 0 = none")
    device: bpy.props.EnumProperty(name="Device", default="OBJECT",
                                   items=[("OBJECT", "Object Setting", ""), ("auto", "Auto", ""),
                                          ("cpu", "CPU", ""), ("cuda", "CUDA", "")])

    _timer = None
    _object_name = ""

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        return obj is not None and obj.name not in JOBS

    def _settings(self, obj):
        s = obj.neuvol
        return (self.ratio or s.ratio, self.time_limit or s.time_limit,
                s.device if self.device == "OBJECT" else self.device,
                s.max_bytes if self.max_bytes < 0 else self.max_bytes)

    @reports_errors
    def execute(self, context):
        from ..core.errors import NeuvolError

        obj = active_neural_object(context)
        job, _ = start_job(obj, *self._settings(obj))
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            job.wait(on_progress=lambda j: (show_progress(obj, j), wm.progress_update(int(100 * j.fraction))))
        except TrainingError as err:
            finish_job(obj, job)
            raise NeuvolError(f"{obj.name}: {err}") from None
        except BaseException:
            job.close()
            JOBS.pop(obj.name, None)
            obj.neuvol.training = False
            raise
        finally:
            wm.progress_end()
        finish_job(obj, job)
        self.report({"INFO"}, f"{obj.name}: {obj.neuvol.status}")
        return {"FINISHED"}

    @reports_errors
    def invoke(self, context, event):
        obj = active_neural_object(context)
        start_job(obj, *self._settings(obj))
        self._object_name = obj.name
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        obj = bpy.data.objects.get(self._object_name)
        job = JOBS.get(self._object_name)
        if obj is None or job is None:
            if job is not None:
                job.close()
                JOBS.pop(self._object_name, None)
            return self._end(context, {"CANCELLED"})
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        job.poll()
        show_progress(obj, job)
        context.workspace.status_text_set(f"Neural volume {obj.name}: {job.status}  (Esc: stop and keep the best model)")
        _redraw_all(context)
        if job.running:
            return {"RUNNING_MODAL"}
        finish_job(obj, job)
        if job.error is not None:
            self.report({"ERROR"}, f"{obj.name}: {job.error}")
            return self._end(context, {"CANCELLED"})
        self.report({"INFO"}, f"{obj.name}: {obj.neuvol.status}")
        return self._end(context, {"FINISHED"})

    def _end(self, context, result):
        context.window_manager.event_timer_remove(self._timer)
        context.workspace.status_text_set(None)
        _redraw_all(context)
        return result


class NEUVOL_OT_cancel_compress(bpy.types.Operator):
    """Stop training early; the best model so far is kept and saved"""

    bl_idname = "neuvol.cancel_compress"
    bl_label = "Cancel Training"

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        return obj is not None and obj.name in JOBS

    def execute(self, context):
        JOBS[active_neural_object(context).name].cancel()
        return {"FINISHED"}


def draw_status(self, context) -> None:
    """Status bar: a progress bar per running training job."""
    for name, job in JOBS.items():
        self.layout.progress(factor=job.fraction, type="BAR", text=f"{name}: {job.status}")


def kill_all() -> None:
    for job in JOBS.values():
        job.close()
    JOBS.clear()


CLASSES = (NEUVOL_OT_compress, NEUVOL_OT_cancel_compress)
