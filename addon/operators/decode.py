"""Decode to Volume: write the asset out as a VDB (a sequence asset: one VDB per source frame) and
show it as a native Volume object, so Cycles and EEVEE render it with the scene's lighting.

The grid `density` holds the normalised density (0 = data min, 1 = data max); the Volume object
sits under the neural-volume Empty in the asset's voxel space, with a density per voxel that
follows the Density Scale (`addon/render/native_volume.py`), so it lines up and looks the same at any decode
resolution and object scale.
A sequence becomes a native Volume sequence (`name_####.vdb`, every whole frame from the first
to the last keyframe) timed so that each scene frame shows the frame the neural object shows.
"""
from __future__ import annotations

import os

import bpy

from ...core.errors import NeuvolError
from ...core.volume.files import write_volume
from ...core.volume.sequence import parse_pattern
from .. import jobs
from ..compat import BLEND_RELATIVE, openvdb_status
from ..jobs.worker import WorkerJob
from ..package import cache_dir
from ..render.native_volume import ensure_world, show_file, voxel_index_to_local
from ..render.renderer_cache import point_sampler
from ..reporting import reports_errors
from ..scene.objects import active_neural_object, not_editable, play_as_sequence
from ..scene.scene_time import OFFSET_KEY, whole_frames
from ..scene.sequences import plays_natively
from ..scene.storage import has_asset, load_object_asset


def decoded_path(obj, sequence: bool = False) -> str:
    """Next to the .blend (else in the file's cache); a sequence in a folder of its own."""
    name = bpy.path.clean_name(obj.name) + "_decoded"
    base = os.path.dirname(bpy.data.filepath) if bpy.data.filepath else str(cache_dir("decoded"))
    if sequence:
        return os.path.join(base, name, name + "_####.vdb")
    return os.path.join(base, name + ".vdb")


def decode_job(obj, dims: tuple[int, int, int], filepath: str) -> jobs.Job:
    """Decode `obj`'s asset into VDB file(s) on a worker thread, all files or none (Cancel stops it
    and writes nothing); the native Volume object is made or updated when it is done."""
    from ...core.evaluation.to_files import write_decoded  # numba: loaded at the first decode, not at start-up

    asset = load_object_asset(obj)
    if len(asset.keyframes) > 1:
        text = filepath or decoded_path(obj, sequence=True)
        pattern = parse_pattern(text)
        if not plays_natively(pattern):
            raise NeuvolError(f"{text}: Blender plays a VDB sequence only with the frame number right before "
                              f"the extension (name_####.vdb)")
        frames = whole_frames(asset)
        outputs = [(pattern.path(n), float(n)) for n in frames]
    else:
        frames, outputs = None, [(filepath or decoded_path(obj), None)]
    sampler = point_sampler(asset)

    def work(job):
        def progress(done: int, total: int) -> None:
            job.check()
            job.report(done / total, f"{done} of {total} files" if total > 1 else None)

        os.makedirs(os.path.dirname(str(outputs[0][0])), exist_ok=True)
        try:
            write_decoded(asset, outputs, dims, normalised=True, index_to_world=voxel_index_to_local(dims, asset.dims),
                          sampler=sampler, progress=progress, write=job.on_main(write_volume))
        finally:
            sampler.close()

    def finish(job, obj) -> str:
        path = str(outputs[0][0])
        if obj is None:
            return f"decoded {job.label} into {path} (its object is gone)"
        decoded = show_file(obj, path, asset.dims)
        scene = bpy.context.scene
        if ensure_world(scene):
            world_note = f"; added a black World to {scene.name} (Blender 5.0 renders VDB volumes invisible without one)"
        else:
            world_note = ""
        if frames is not None:
            play_as_sequence(decoded.data, frames[0], frames[-1], float(obj.get(OFFSET_KEY, 0.0)))
        else:
            decoded.data.is_sequence = False
        decoded.data.grids.load()
        what = f"{len(frames)} frames " if frames is not None else ""
        return f"Decoded {obj.name}: {what}{dims[0]}x{dims[1]}x{dims[2]} into {path}{world_note}"

    return jobs.Job("Decoding", obj.name, WorkerJob(work), finish=finish, object_uid=obj.session_uid)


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

    wait: bpy.props.BoolProperty(name="Wait", default=True, options={"HIDDEN", "SKIP_SAVE"},
                                 description="Block until the files are written (scripts); from the UI it "
                                             "decodes in the background")

    @classmethod
    def poll(cls, context):
        obj = active_neural_object(context)
        if obj is None or not has_asset(obj):
            return False
        why = (not_editable(obj) or (f"{obj.name} is being decoded" if jobs.job_of(obj, "Decoding") else None)
               or (None if openvdb_status()[0] else f"{openvdb_status()[1]}: decoding writes .vdb files"))
        if why:
            cls.poll_message_set(why)
            return False
        return True

    def invoke(self, context, event):
        self.wait = False
        return self.execute(context)

    @reports_errors
    def execute(self, context):
        obj = active_neural_object(context)
        asset = load_object_asset(obj)
        dims = tuple(self.resolution) if all(self.resolution) else (
            tuple(obj.neuvol.decode_resolution) if all(obj.neuvol.decode_resolution) else tuple(asset.dims))
        job = decode_job(obj, dims, os.path.abspath(bpy.path.abspath(self.filepath)) if self.filepath else "")
        return jobs.run(job, self, context)


CLASSES = (NEUVOL_OT_decode_to_volume,)
