"""Compress: train the active neural volume's asset in a separate process.

The Train button (`invoke`) and Repeat Last start the training as a background job
(`addon/jobs/__init__.py`): Blender stays responsive, progress shows in the panel and the status bar, Cancel
(or Esc over them) stops early and keeps the best model. A script's `bpy.ops.neuvol.compress()`
(`wait=True`, the default) blocks until the asset is saved. Either way the result lands on the
object as one undo step.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import bpy

from ...core.cli.arguments import DEFAULT_TIME_ENCODING, compress_argv
from ...core.errors import NeuvolError
from ...core.model.config import NetworkConfig
from ...core.pipeline.settings import CompressSettings
from ...core.train.settings import DEVICES
from ...core.util.choices import items
from .. import jobs
from ..jobs import training_python
from ..jobs.training_input import TrainingInput, training_input
from ..jobs.training_process import SNAPSHOT_EVERY_S, TrainingJob, child_environment, cli_command, format_seconds
from ..package import ROOT_DIR, ROOT_PACKAGE, cache_dir, preferences
from ..reporting import reports_errors
from ..scene.objects import active_neural_object, is_neural, not_editable, show_original
from ..scene.storage import (EMBED_MAX_KB, asset_file, default_asset_path, forget_cached, has_asset, retrain_path,
                             set_path, sync_embedding)


def object_settings(obj, ratio: float = 0.0, time_limit: float = 0.0, max_bytes: int = -1, epochs: int = 0,
                    device: str = "") -> CompressSettings:
    """What training `obj` asks for: its Compress settings, each overridden when given (ratio,
    time limit > 0; max bytes >= 0, where 0 is no bound; a device). `epochs` > 0 trains that many
    epochs instead of for the time limit (the same training on any machine, however busy)."""
    s = obj.neuvol
    max_bytes = s.max_bytes if max_bytes < 0 else max_bytes
    sequence = bool(s.source_frames)
    return CompressSettings(
        ratio=None if max_bytes > 0 else (ratio or s.ratio), max_bytes=max_bytes if max_bytes > 0 else None,
        network=NetworkConfig(time_encoding=DEFAULT_TIME_ENCODING if sequence else "none"),
        epochs=epochs if epochs > 0 else None, time_limit=None if epochs > 0 else (time_limit or s.time_limit),
        device=device or s.device, keyframe_every=s.keyframe_every if sequence else CompressSettings.keyframe_every,
        train_every=s.train_every if sequence else CompressSettings.train_every,
        latent_bits=s.latent_coding if s.latent_coding in ("auto", "plain") else float(s.latent_coding))


def training_args(obj, output: str, settings: CompressSettings, folder: Path) -> tuple[TrainingInput, list[str]]:
    """The training source (hand-over files planned in `folder`) and the CLI arguments for it."""
    source = training_input(obj, folder)
    args = compress_argv(source.source, output, settings, sequence=bool(source.frames), frames=source.frames or None,
                         shape=source.shape, dtype=source.dtype or None, snapshot_every=SNAPSHOT_EVERY_S)
    return source, args


def own_asset_path(obj) -> None:
    """Give `obj` an asset file no other object uses: a duplicate (Shift+D copies the properties)
    must not train over its original's asset."""
    mine = asset_file(obj)
    if mine is None or any(o is not obj and is_neural(o) and asset_file(o) == mine for o in bpy.data.objects):
        # set_path records it too: the copied record of the original's file must not resolve instead
        set_path(obj, "asset_path", bpy.path.abspath(default_asset_path(obj)))


def training_output(obj) -> Path:
    """The file training `obj` writes: its own asset path, or beside it when a model is there
    already (storage.retrain_path); the object points at it once the training has finished."""
    own_asset_path(obj)
    return retrain_path(asset_file(obj))


def training_job(obj, settings: CompressSettings) -> jobs.Job:
    """The job that trains `obj`'s asset. Its work first checks the Training Python and writes the
    hand-over files (on a worker thread), then runs the CLI there."""
    output = str(training_output(obj))
    folder = Path(tempfile.mkdtemp(prefix=f"{bpy.path.clean_name(obj.name)}-", dir=cache_dir("training")))
    try:
        source, args = training_args(obj, output, settings, folder)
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
    work = TrainingJob(cli_command(python, ROOT_DIR, args, ROOT_PACKAGE, handed), output=output,
                       env=child_environment(dict(os.environ)), prepare=prepare,
                       cleanup=lambda: shutil.rmtree(folder, ignore_errors=True))
    return track(obj, work)


def track(obj, work: TrainingJob) -> jobs.Job:
    """The job that follows a training process for `obj` and records its outcome on it."""
    first_asset = not has_asset(obj)
    return jobs.Job("Training", obj.name, work, object_uid=obj.session_uid,
                    finish=lambda job, o: _trained(job, o, first_asset), failed=_failed)


def _trained(job: jobs.Job, obj, first_asset: bool) -> str:
    """Record the result on the object (its asset path, stats, embedded copy: one undo step).
    After its first asset exactly one of original and neural renders: the neural; the original is
    kept, excluded (Show Original compares), and the asset is embedded when it is at most the
    Embed Assets Up To preference."""
    done = job.work.result
    if obj is None:
        return f"training finished; the asset is saved in {done.output} (its object is gone)"
    s = obj.neuvol
    set_path(obj, "asset_path", done.output)
    s.psnr_db, s.achieved_ratio, s.asset_bytes = done.psnr_db, done.ratio, done.asset_bytes
    s.original_bytes, s.train_seconds = float(done.original_bytes), done.train_seconds
    frames = f" over {done.frames} frames ({len(done.keyframes or [])} keyframes)" if done.frames else ""
    s.status = (f"{'stopped early' if job.work.cancelled else 'done'}: {s.psnr_db:.2f} dB{frames}, "
                f"ratio {s.achieved_ratio:.1f}, {s.asset_bytes} bytes in {format_seconds(s.train_seconds)}")
    if first_asset:
        prefs = preferences()
        limit = (prefs.embed_max_kb if prefs is not None else EMBED_MAX_KB) * 1024
        s.embed = done.asset_bytes <= limit
    sync_embedding(obj)
    forget_cached(obj)
    if first_asset:
        s.compare_original = False
        show_original(obj, False)
    return f"{obj.name}: {s.status}"


def _failed(job: jobs.Job, obj) -> None:
    if obj is not None:
        obj.neuvol.status = f"failed: {job.work.error}"


class NEUVOL_OT_compress(bpy.types.Operator):
    """Train a compact neural asset for the active neural volume (in a separate process)"""

    bl_idname = "neuvol.compress"
    bl_label = "Compress"
    bl_options = {"REGISTER", "UNDO"}

    ratio: bpy.props.FloatProperty(name="Ratio", default=0.0, min=0.0,
                                   description="Target compression ratio; 0 = the object's setting")
    time_limit: bpy.props.FloatProperty(name="Time Limit", default=0.0, min=0.0,
                                        description="Training seconds; 0 = the object's setting")
    max_bytes: bpy.props.IntProperty(name="Max Bytes", default=-1, min=-1,
                                     description="Upper bound on the asset size; -1 = the object's setting, 0 = none")
    epochs: bpy.props.IntProperty(name="Epochs", default=0, min=0,
                                  description="Train this many epochs instead of for the Time Limit (the same "
                                              "training on any machine, however busy); 0 = the Time Limit")
    device: bpy.props.EnumProperty(name="Device", default="OBJECT",
                                   description="Where training runs; Object Setting = the object's Device",
                                   items=[("OBJECT", "Object Setting", "The object's Device setting"), *items(DEVICES)])
    wait: bpy.props.BoolProperty(name="Wait", default=True, options={"HIDDEN", "SKIP_SAVE"},
                                 description="Block until the asset is saved (scripts); the Train button and "
                                             "Repeat Last train in the background")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        if obj is None:
            return False
        why = not_editable(obj) or (f"{obj.name} is training already" if jobs.job_of(obj, "Training") else None)
        if why:
            cls.poll_message_set(why)
            return False
        return True

    @reports_errors
    def execute(self, context):
        obj = active_neural_object(context)
        settings = object_settings(obj, self.ratio, self.time_limit, self.max_bytes, self.epochs,
                                   "" if self.device == "OBJECT" else self.device)
        length = (f"{settings.epochs} epochs" if settings.epochs else f"up to {format_seconds(settings.time_limit)}")
        return jobs.run(training_job(obj, settings), self, context, started=f"{obj.name}: training for {length}")

    def invoke(self, context, event):
        self.wait = False
        return self.execute(context)


class NEUVOL_OT_cancel_compress(bpy.types.Operator):
    """Stop training early; the best model so far is kept and saved"""

    bl_idname = "neuvol.cancel_compress"
    bl_label = "Cancel Training"

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        return obj is not None and jobs.job_of(obj, "Training") is not None

    def execute(self, context):
        jobs.cancel(jobs.job_of(active_neural_object(context), "Training"))
        return {"FINISHED"}


CLASSES = (NEUVOL_OT_compress, NEUVOL_OT_cancel_compress)
