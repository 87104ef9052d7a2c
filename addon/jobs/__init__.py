"""Long work that Blender keeps drawing around: training, rendering, decoding, sequence imports.

Each job is registered under an id of its own and finds the object it works for by the object's
`session_uid`, which stays the same when the object is renamed or the user undoes and redoes,
so a rename never stops a job and a job never updates the wrong object. A timer polls every job
(`tick`), shows its progress in the status bar and the panels, and when it ends runs its
`finish` on the main thread, which applies the result and pushes an undo step, so Ctrl+Z /
Ctrl+Shift+Z after a job step over its result as over any other edit. When a file is opened or
reverted (`load_pre`) every job of the old file is cancelled: training still saves its best
model into the asset file; the objects it would have updated are gone with the file.

Operators call `run`: from scripts (and in background mode, where timers do not run) it drives
the job to the end before returning (`run_blocking`); from the UI it starts the job and returns
at once (`start`). Esc cancels a job only while the cursor is over the status bar or a
3D view's sidebar (`esc_cancels`), so Esc to stop playback or leave a menu never stops training.
"""
from __future__ import annotations

import atexit
import traceback
import uuid
from dataclasses import dataclass, field
from typing import Callable

import bpy

from ...core.errors import NeuvolError
from ..reporting import redraw
from ..scene.objects import active_neural_object
from .worker import JobError

INTERVAL = 0.25


@dataclass
class Job:
    kind: str  # "Training", "Rendering", "Decoding", "Importing": what the status bar says
    label: str  # the object's (or file's) name when the job started
    work: object  # training.TrainingJob or background.WorkerJob
    finish: Callable[["Job", object], str]  # (job, its object or None) -> report; main thread, on success
    object_uid: int | None = None
    failed: Callable[["Job", object], None] | None = None  # (job, its object or None); on failure
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    orphaned: bool = False  # its file was closed

    def title(self) -> str:
        obj = object_of(self)
        return f"{self.kind} {obj.name if obj is not None else self.label}"


JOBS: dict[str, Job] = {}


def object_of(job: Job):
    """The job's object now (renamed, or restored by undo), or None when it is gone."""
    if job.object_uid is None or job.orphaned:
        return None
    return next((o for o in bpy.data.objects if o.session_uid == job.object_uid), None)


def job_of(obj, kind: str | None = None) -> Job | None:
    """The running job working for `obj` (of `kind`), if any."""
    return next((j for j in JOBS.values() if j.object_uid == obj.session_uid and not j.orphaned
                 and (kind is None or j.kind == kind)), None)


def _complete(job: Job) -> str:
    """Close the job and apply its outcome; the report line, or NeuvolError for a failure. A job
    whose file was closed applies nothing to the file open now."""
    JOBS.pop(job.id, None)
    job.work.close()
    if job.orphaned:
        outcome = job.work.error or "done"
        raise NeuvolError(f"{job.title()}: {outcome} after its file was closed")
    obj = object_of(job)
    if job.work.error is not None:
        if job.failed is not None:
            job.failed(job, obj)
        raise NeuvolError(f"{job.title()}: {job.work.error}")
    return job.finish(job, obj)


def _in_window(call):
    """Run `call` with a window's context (a timer has none, so `context.view_layer` would be the
    scene's first view layer instead of the one the artist works in)."""
    wm = bpy.context.window_manager
    window = wm.windows[0] if wm is not None and wm.windows else None
    if window is None:
        return call()
    with bpy.context.temp_override(window=window):
        return call()


def run_blocking(job: Job, on_progress: Callable | None = None) -> str:
    """Start `job` and drive it to the end here (scripts, background mode); the report line."""
    JOBS[job.id] = job
    job.work.start()
    wm = bpy.context.window_manager
    wm.progress_begin(0, 100)
    try:
        try:
            job.work.wait(on_progress=lambda w: (wm.progress_update(int(100 * w.fraction)),
                                                 on_progress and on_progress(w)))
        except JobError:
            pass  # _complete raises it with the job's title
        return _complete(job)
    except BaseException:
        JOBS.pop(job.id, None)
        job.work.close()
        raise
    finally:
        wm.progress_end()


def start(job: Job) -> Job:
    """Start `job` in the background; the timer follows it to the end."""
    JOBS[job.id] = job
    job.work.start()
    if not bpy.app.timers.is_registered(tick):
        bpy.app.timers.register(tick, first_interval=INTERVAL, persistent=True)
    return job


def run(job: Job, operator, context, started: str | None = None) -> set[str]:
    """An operator's job: to the end here when `operator.wait` (scripts, background mode), its
    outcome reported by the operator; else in the background (Esc watches it) with `started`
    reported now, when given."""
    if operator.wait:
        operator.report({"INFO"}, run_blocking(job))
    else:
        start(job)
        watch(context)
        if started:
            operator.report({"INFO"}, started)
    return {"FINISHED"}


def tick() -> float | None:
    """Timer: poll every job, finish the ended ones, redraw what shows progress."""
    for job in list(JOBS.values()):
        job.work.poll()
        if job.work.running:
            continue
        title, orphaned = job.title(), job.orphaned
        try:
            message, kind = _in_window(lambda: _complete(job)), "INFO"
        except NeuvolError as err:
            message, kind = str(err), "INFO" if job.work.cancelled else "ERROR"
        except Exception as err:  # noqa: BLE001 - a bug in a finish must not stop the timer for every other job
            traceback.print_exc()
            message, kind = f"{title}: failed: {' '.join(str(err).split()) or type(err).__name__}", "ERROR"
        if orphaned:
            print(f"neuvol: {message}")
            continue
        report(kind, message)
        if kind == "INFO":
            _undo_push(f"{title}: done")
    redraw("VIEW_3D", "PROPERTIES", "STATUSBAR", "IMAGE_EDITOR")
    return INTERVAL if JOBS else None


def cancel(job: Job) -> None:
    job.work.cancel()


@bpy.app.handlers.persistent
def cancel_all_on_load(*_args) -> None:
    """load_pre: the old file's objects go away; training still saves its best model. Blender
    drops modal handlers with the file, so the Esc watcher starts again with the next job."""
    NEUVOL_OT_watch_jobs._running = False
    for job in JOBS.values():
        job.orphaned = True
        job.work.cancel()


def kill_all() -> None:
    """Unregister or quit: stop everything now (training does not get to save), without waiting
    for a preparation that may be checking a slow interpreter."""
    NEUVOL_OT_watch_jobs._running = False
    for job in list(JOBS.values()):
        job.work.kill()
    JOBS.clear()
    if bpy.app.timers.is_registered(tick):
        bpy.app.timers.unregister(tick)


# ----------------------------------------------------------------------------- UI plumbing


def report(kind: str, message: str) -> None:
    """Show `message` like an operator's report (status bar, Info editor); print it headless."""
    wm = bpy.context.window_manager
    window = wm.windows[0] if wm is not None and wm.windows else None
    if window is None:
        print(f"neuvol: {message}")
        return
    with bpy.context.temp_override(window=window):
        try:
            bpy.ops.neuvol.report(kind=kind, message=message)
        except RuntimeError:  # an ERROR report is raised to the Python caller once it is shown
            pass


def _undo_push(message: str) -> None:
    """An undo step for what a job's finish changed (a timer is no operator: nothing else pushes one)."""
    wm = bpy.context.window_manager
    window = wm.windows[0] if wm is not None and wm.windows else None
    if window is None:
        bpy.ops.ed.undo_push(message=message)
        return
    with bpy.context.temp_override(window=window):
        bpy.ops.ed.undo_push(message=message)


def esc_cancels(areas, x: int, y: int) -> bool:
    """Whether an Esc at window position (x, y) is meant for a job: over the status bar (where
    jobs show their progress) or a 3D view's sidebar (where the panels show it)."""
    for area in areas:
        if not (area.x <= x < area.x + area.width and area.y <= y < area.y + area.height):
            continue
        if area.type == "STATUSBAR":
            return True
        if area.type == "VIEW_3D":
            return any(r.type == "UI" and r.x <= x < r.x + r.width and r.y <= y < r.y + r.height
                       for r in area.regions)
    return False


class NEUVOL_OT_report(bpy.types.Operator):
    """Show a background job's outcome in the status bar and the Info editor"""

    bl_idname = "neuvol.report"
    bl_label = "Neural Volume Report"
    bl_options = {"INTERNAL"}

    kind: bpy.props.EnumProperty(items=[("INFO", "Info", "A job finished"), ("ERROR", "Error", "A job failed")],
                                 name="Kind", description="Report type")
    message: bpy.props.StringProperty(name="Message", description="What to report")

    def execute(self, context):
        self.report({self.kind}, self.message)
        return {"FINISHED"}


class NEUVOL_OT_cancel_job(bpy.types.Operator):
    """Stop this job: training stops early and keeps the best model so far; a render or decode
    stops and writes nothing"""

    bl_idname = "neuvol.cancel_job"
    bl_label = "Cancel"
    bl_options = {"INTERNAL"}

    job_id: bpy.props.StringProperty(name="Job", description="Id of the job to cancel", options={"HIDDEN"})

    def execute(self, context):
        job = JOBS.get(self.job_id)
        if job is not None:
            cancel(job)
        return {"FINISHED"}


class NEUVOL_OT_watch_jobs(bpy.types.Operator):
    """Esc over the status bar or the sidebar cancels the job shown there (the active object's,
    else the newest)"""

    bl_idname = "neuvol.watch_jobs"
    bl_label = "Watch Neural Volume Jobs"
    bl_options = {"INTERNAL"}

    _running = False

    def invoke(self, context, event):
        if NEUVOL_OT_watch_jobs._running:
            return {"CANCELLED"}
        NEUVOL_OT_watch_jobs._running = True
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if not JOBS:
            NEUVOL_OT_watch_jobs._running = False
            return {"CANCELLED"}
        if event.type == "ESC" and event.value == "PRESS" and esc_cancels(context.window.screen.areas,
                                                                            event.mouse_x, event.mouse_y):
            obj = active_neural_object(context)
            job = (job_of(obj) if obj is not None else None) or list(JOBS.values())[-1]
            cancel(job)
            return {"RUNNING_MODAL"}  # this Esc was for the job
        return {"PASS_THROUGH"}

    def cancel(self, context):
        NEUVOL_OT_watch_jobs._running = False  # Blender dropped the handler (file load, window closed)


def watch(context) -> None:
    """From an operator's invoke: let Esc reach the jobs while any runs."""
    if context.window is not None:
        bpy.ops.neuvol.watch_jobs("INVOKE_DEFAULT")


def draw_status(self, context) -> None:
    """Status bar: a progress bar and a cancel button per job."""
    for job in JOBS.values():
        row = self.layout.row(align=True)
        row.progress(factor=job.work.fraction, type="BAR", text=f"{job.title()}: {job.work.status}")
        row.operator("neuvol.cancel_job", text="", icon="X").job_id = job.id


def draw_progress(layout, job: Job) -> None:
    """A panel's view of a running job."""
    row = layout.row(align=True)
    row.progress(factor=job.work.fraction, type="BAR", text=job.work.status)
    row.operator("neuvol.cancel_job", text="", icon="CANCEL").job_id = job.id


CLASSES = (NEUVOL_OT_report, NEUVOL_OT_cancel_job, NEUVOL_OT_watch_jobs)
HANDLERS = (("load_pre", cancel_all_on_load),)


def register() -> None:
    bpy.types.STATUSBAR_HT_header.append(draw_status)
    atexit.register(kill_all)  # quitting Blender must not leave training processes behind


def unregister() -> None:
    atexit.unregister(kill_all)
    bpy.types.STATUSBAR_HT_header.remove(draw_status)
    kill_all()
