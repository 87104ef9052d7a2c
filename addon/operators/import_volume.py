"""Import operators: a volume file, a sequence of frames, an existing Volume object or a fluid
domain's cache becomes a neural-volume object.

The original stays visible as a native Volume object (parented to the neural one) until the
asset exists; raw/npy data (voxel size 1, no placement of its own) is scaled to `size` and centred
at the 3D cursor, a VDB keeps its own transform, an .nvol asset its stored one.

A sequence (a frame pattern `name_####.vdb`, a numbered file with its sibling frames, several
chosen frames, a folder of frames or a fluid cache) is recorded as a pattern plus a frame list
and placed by the union of its frames' boxes; its timing follows `addon/scene/sequences.py`: scene frame 1
shows the first frame as in Blender's own volume import, a native sequence or fluid domain
keeps its own timing through `neuvol_frame_offset`.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper

from ...core.asset.format import load_asset
from ...core.errors import NeuvolError
from ...core.volume.files import DTYPES, parse_raw_name, read_volume, write_volume
from ...core.volume.sequence import (files_pattern, find_frames, format_frames, is_sequence, parse_frames,
                                     parse_pattern, scan_sequence, sibling_pattern)
from ...core.volume.volume import DEFAULT_GRID, Volume, normalised_to_world
from .. import compat, jobs
from ..jobs.worker import WorkerJob
from ..package import cache_dir
from ..properties import DTYPE_ITEMS
from ..reporting import reports_errors
from ..scene.objects import create_neural_object, native_volume_object, play_as_sequence
from ..scene.scene_time import OFFSET_KEY
from ..scene.placement import fitted_index_to_world, unit_index_to_world
from ..scene.sequences import (blender_frame_pattern, fluid_cache_pattern, fluid_cell_to_object, fluid_index_to_world,
                               neural_offset, plays_natively)
from ..scene.storage import set_path


def _record_source(obj, path: str, volume, grid: str) -> None:
    s = obj.neuvol
    set_path(obj, "source_path", path)
    s.source_grid = grid
    s.source_dims = volume.dims
    dtype = str(volume.data.dtype)
    s.source_dtype = dtype if dtype in DTYPES else "float32"
    s.original_bytes = float(volume.nbytes)


def _record_sequence(obj, pattern: str, box) -> None:
    """The source of a sequence: pattern, frames and what they weigh together (all frames)."""
    s = obj.neuvol
    set_path(obj, "source_path", parse_pattern(pattern).text())  # smoke_%04d.vdb -> smoke_####.vdb
    s.source_frames = format_frames(box.frames)
    s.source_frame_count = len(box.frames)
    s.source_grid = box.grid_name if pattern.lower().endswith(".vdb") else ""
    s.source_dims = box.dims
    dtype = str(box.dtype)
    s.source_dtype = dtype if dtype in DTYPES else "float32"
    s.original_bytes = float(box.nbytes)


def _sequence_name(pattern: str) -> str:
    """smoke_####_64x96x64.vdb -> smoke, fluid_data_%04d.vdb -> fluid_data."""
    stem = re.sub(r"#+|%0?\d*d", "", Path(pattern).stem)
    stem = re.sub(r"_\d+x\d+x\d+(_[a-z0-9]+)?$", "", stem)
    return stem.strip("_.- ") or Path(pattern).parent.name or "sequence"


def _scan(pattern: str, frames: list[int] | None, progress=None, **read):
    box = scan_sequence(pattern, frames=frames, progress=progress, **read)
    if len(box.frames) < 2:
        raise NeuvolError(f"{pattern}: a sequence needs at least two frames, found {len(box.frames)}")
    return box


def scan_job(label: str, pattern: str, frames: list[int] | None, place, **read) -> jobs.Job:
    """A sequence's frames are read one at a time to find their box (minutes for a long cache) on a
    worker thread; `place(box)` then makes the objects on the main thread and returns the report."""
    def work(job):
        def progress(done: int, total: int) -> None:
            job.check()
            job.report(done / total, f"frame {done} of {total}")

        return _scan(pattern, frames, progress=progress, **read)

    return jobs.Job("Importing", label, WorkerJob(work), finish=lambda job, _obj: place(job.work.result))


WAIT = dict(name="Wait", default=True, options={"HIDDEN", "SKIP_SAVE"},
            description="Block until a sequence is scanned (scripts); from the UI it is scanned in the background")


def write_preview_vdb(volume, name: str) -> str:
    """The original as a VDB in the unit box, in the file's cache, for a native Volume object."""
    target = cache_dir("previews") / f"{bpy.path.clean_name(name)}_{volume.dims[0]}x{volume.dims[1]}x{volume.dims[2]}.vdb"
    data = np.asarray(volume.data, dtype=np.float32)
    write_volume(str(target), Volume(data, index_to_world=unit_index_to_world(volume.dims)))
    return str(target)


def apply_asset_stats(obj, asset, asset_bytes: int) -> None:
    """Panel statistics from an asset file's header (quality and training sections)."""
    header = asset.header
    quality, source, training = (header.get(k, {}) or {} for k in ("quality", "source", "training"))
    s = obj.neuvol
    s.psnr_db = float(quality.get("psnr_db", 0.0) or 0.0)
    s.achieved_ratio = float(quality.get("ratio", 0.0) or 0.0)
    s.asset_bytes = int(asset_bytes)
    s.original_bytes = float(source.get("bytes", 0) or 0)
    s.train_seconds = float(training.get("seconds", 0.0) or 0.0)


class NEUVOL_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Import a volume (.raw, .npy, .vdb), a sequence of frames or a neural asset (.nvol) as a neural-volume object"""

    bl_idname = "neuvol.import_volume"
    bl_label = "Import Volume"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.raw;*.npy;*.vdb;*.nvol", options={"HIDDEN"})
    files: bpy.props.CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    use_sequence: bpy.props.BoolProperty(name="Sequence", default=True,
                                         description="A numbered file (name_0001.vdb) imports with its sibling frames "
                                                     "as one time-varying volume, and several chosen files as one "
                                                     "sequence; off: each file on its own")
    frames: bpy.props.StringProperty(name="Frames",
                                     description="Source frames of a sequence, e.g. 1-100, 1-100:2 or 1,5,9-12; "
                                                 "empty = every frame file")
    dims: bpy.props.IntVectorProperty(name="Dimensions", size=3, min=0, default=(0, 0, 0),
                                      description="Voxels in x, y, z of a .raw file; 0 = from the file name NAME_XxYxZ_DTYPE.raw")
    dtype: bpy.props.EnumProperty(name="Type", items=[("auto", "From Name", "From the file name")] + DTYPE_ITEMS,
                                  default="auto", description="Voxel type of a .raw file")
    grid: bpy.props.StringProperty(name="Grid", description="VDB grid to import; empty = the first")
    size: bpy.props.FloatProperty(name="Size", default=2.0, min=1e-6, unit="LENGTH",
                                  description="Longest side of a .raw/.npy volume in scene units")
    show_original: bpy.props.BoolProperty(name="Show Original", default=True,
                                          description="Show the original as a native Volume object")
    wait: bpy.props.BoolProperty(**WAIT)

    def invoke(self, context, event):
        self.wait = False
        return super().invoke(context, event)

    def check(self, context):
        """File browser: prefill dims/type from a NAME_XxYxZ_DTYPE.raw name."""
        parsed = parse_raw_name(self.filepath) if self.filepath.lower().endswith(".raw") else None
        if parsed is None:
            return False
        dims, dtype = parsed
        changed = tuple(self.dims) != tuple(dims) or self.dtype != str(dtype)
        self.dims, self.dtype = dims, str(dtype)
        return changed

    @reports_errors
    def execute(self, context):
        paths = self._chosen_paths()
        if len(paths) > 1 and not self.use_sequence:
            objs = [self._import_file(context, path) for path in paths]
            self.report({"INFO"}, f"Imported {len(objs)} volumes")
            return {"FINISHED"}
        source = self._sequence_source(paths)
        if source is not None:
            return jobs.run(self._sequence_job(context, *source), self, context)
        obj = self._import_file(context, paths[0])
        self.report({"INFO"}, f"Imported {obj.name} ({obj.neuvol.source_dims[0]}x{obj.neuvol.source_dims[1]}x{obj.neuvol.source_dims[2]})")
        return {"FINISHED"}

    def _chosen_paths(self) -> list[str]:
        """The file browser's selection when several files are chosen, else `filepath`."""
        names = [f.name for f in self.files if f.name]
        if len(names) > 1:
            folder = bpy.path.abspath(self.directory)
            return [os.path.join(folder, name) for name in names]
        return [bpy.path.abspath(self.filepath)]

    def _sequence_source(self, paths: list[str]) -> tuple[str, list[int] | None] | None:
        """(pattern, frames or None for every file) when the choice is a sequence, else None."""
        frames = parse_frames(self.frames) if self.frames.strip() else None
        if len(paths) > 1:
            pattern, chosen = files_pattern(paths)
            return pattern.text(), frames if frames is not None else chosen
        path = paths[0]
        if os.path.isdir(path):
            fluid = fluid_cache_pattern(path)
            return (fluid.text() if fluid is not None else find_frames(path)[0].text()), frames
        if is_sequence(path):
            return path, frames
        if not os.path.isfile(path):
            raise NeuvolError(f"{path}: no such file")
        siblings = sibling_pattern(path) if self.use_sequence and not path.lower().endswith(".nvol") else None
        if siblings is not None:
            return siblings.text(), frames
        if frames is not None:
            raise NeuvolError(f"{path}: Frames applies to sequences; this file has no numbered sibling frames")
        return None

    def _import_file(self, context, path: str):
        if not os.path.isfile(path):
            raise NeuvolError(f"{path}: no such file")
        ext = Path(path).suffix.lower()
        name = re.sub(r"_\d+x\d+x\d+_[a-z0-9]+$", "", Path(path).stem) or Path(path).stem  # fuel_64x33x32_uint8 -> fuel
        if ext == ".nvol":
            return self._import_asset(context, path, name)
        if ext == ".vdb":
            return self._import_vdb(context, path, name)
        if ext in (".raw", ".npy"):
            return self._import_array(context, path, name)
        raise NeuvolError(f"{path}: unsupported file type {ext!r} (expected .raw, .npy, .vdb or .nvol)")

    def _sequence_job(self, context, pattern: str, frames: list[int] | None) -> jobs.Job:
        ext = Path(pattern).suffix.lower()
        if ext not in (".raw", ".npy", ".vdb"):
            raise NeuvolError(f"{pattern}: a sequence is made of .raw, .npy or .vdb frames")
        raw = ext == ".raw"
        name, size, cursor = _sequence_name(pattern), self.size, context.scene.cursor.location.copy()
        show_original = self.show_original and ext == ".vdb"

        def place(box) -> str:
            context = bpy.context
            if ext == ".vdb":
                n2w = box.normalised_to_world()
            else:
                n2w = normalised_to_world(box.dims, fitted_index_to_world(box.dims, size, cursor))
            obj = create_neural_object(context, name, n2w)
            _record_sequence(obj, pattern, box)
            offset = float(box.frames[0] - 1)  # scene frame 1 shows the first frame, as Blender's volume import does
            obj[OFFSET_KEY] = offset
            if show_original:
                parsed = parse_pattern(pattern)
                original = native_volume_object(context, f"{name} original", str(parsed.path(box.frames[0])), obj,
                                                in_unit_box=False)
                original.data.display.density = 1.0
                if plays_natively(parsed):  # else Blender would read another number as the frame: show the first
                    play_as_sequence(original.data, box.frames[0], box.frames[-1], offset)
                obj.neuvol.original = original
            s = obj.neuvol
            return (f"Imported {obj.name}: {s.source_frame_count} frames ({s.source_frames}) in a "
                    f"{s.source_dims[0]}x{s.source_dims[1]}x{s.source_dims[2]} box")

        return scan_job(name, pattern, frames, place, grid=self.grid or None,
                        shape=tuple(self.dims) if raw and all(self.dims) else None,
                        dtype=None if not raw or self.dtype == "auto" else self.dtype)

    def _import_array(self, context, path, name):
        shape = tuple(self.dims) if all(self.dims) else None
        dtype = None if self.dtype == "auto" else self.dtype
        source = read_volume(path, shape=shape, dtype=dtype)
        placed = Volume(source.data, index_to_world=fitted_index_to_world(source.dims, self.size, context.scene.cursor.location))
        obj = create_neural_object(context, name, placed.normalised_to_world())
        _record_source(obj, path, source, "")
        if self.show_original and compat.openvdb_status()[0]:  # else the panel notes why there is no preview
            obj.neuvol.original = native_volume_object(context, f"{name} original", write_preview_vdb(source, name),
                                                       obj, in_unit_box=True)
        return obj

    def _import_vdb(self, context, path, name):
        source = read_volume(path, grid=self.grid or None)
        obj = create_neural_object(context, name, source.normalised_to_world())
        _record_source(obj, path, source, source.grid_name)
        if self.show_original:
            original = native_volume_object(context, f"{name} original", path, obj, in_unit_box=False)
            original.data.display.density = 1.0
            obj.neuvol.original = original
        return obj

    def _import_asset(self, context, path, name):
        asset = load_asset(path)
        obj = create_neural_object(context, name, asset.normalised_to_world())
        set_path(obj, "asset_path", path)
        obj.neuvol.source_dims = asset.dims
        apply_asset_stats(obj, asset, os.path.getsize(path))
        frames = (asset.header.get("sequence") or {}).get("frames")
        if frames:
            obj.neuvol.source_frames, obj.neuvol.source_frame_count = format_frames(frames), len(frames)
        return obj


class NEUVOL_OT_from_volume_object(bpy.types.Operator):
    """Make a neural-volume object from the active Volume object (its VDB file or sequence, and active grid)"""

    bl_idname = "neuvol.from_volume_object"
    bl_label = "Neural Volume from Volume Object"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "VOLUME"

    wait: bpy.props.BoolProperty(**WAIT)

    def invoke(self, context, event):
        self.wait = False
        return self.execute(context)

    @reports_errors
    def execute(self, context):
        original = context.active_object
        volume = original.data
        if volume.packed_file is not None or not volume.filepath:
            raise NeuvolError(f"{original.name}: the volume has no VDB file on disk (unpack it first)")
        path = os.path.normpath(bpy.path.abspath(volume.filepath, library=volume.library))
        volume.grids.load()
        grid = volume.grids[volume.grids.active_index].name if len(volume.grids) else ""
        if volume.is_sequence:
            return jobs.run(self._sequence_job(original, path, grid), self, context)
        source = read_volume(path, grid=grid or None)
        n2w = np.array(original.matrix_world) @ source.normalised_to_world()
        obj = create_neural_object(context, original.name + " neural", n2w)
        _record_source(obj, path, source, source.grid_name)
        obj.neuvol.original = original
        return {"FINISHED"}

    def _sequence_job(self, original, path: str, grid: str) -> jobs.Job:
        """The files the native sequence plays, at the scene frames it plays them."""
        volume = original.data
        pattern = blender_frame_pattern(path)
        if pattern is None or volume.frame_duration < 1:
            why = "has no frame number before its extension" if pattern is None else "has a frame duration of 0"
            raise NeuvolError(f"{original.name}: a volume sequence whose file {Path(path).name} {why}")
        first, last = volume.frame_offset + 1, volume.frame_offset + volume.frame_duration
        frames = [n for n in sorted(pattern.matches()) if first <= n <= last]
        uid, offset = original.session_uid, float(neural_offset(volume.frame_start, volume.frame_offset))
        loop = volume.sequence_mode if volume.sequence_mode in {"REPEAT", "PING_PONG"} else ""

        def place(box) -> str:
            original = next((o for o in bpy.data.objects if o.session_uid == uid), None)
            if original is None:
                raise NeuvolError(f"{pattern.text()}: its Volume object was deleted while the frames were read")
            obj = create_neural_object(bpy.context, original.name + " neural",
                                       np.array(original.matrix_world) @ box.normalised_to_world())
            _record_sequence(obj, pattern.text(), box)
            obj[OFFSET_KEY] = offset
            obj.neuvol.original = original
            note = (f"; it plays the sequence once and then holds the last frame ({loop.replace('_', '-').lower()} "
                    f"is not followed)" if loop else "")
            return f"Imported {obj.name}: {len(box.frames)} frames ({obj.neuvol.source_frames}){note}"

        return scan_job(original.name, pattern.text(), frames or [first], place, grid=grid or None)


class NEUVOL_OT_from_fluid_domain(bpy.types.Operator):
    """Make a neural-volume object from the active smoke domain's baked OpenVDB cache (density grid)"""

    bl_idname = "neuvol.from_fluid_domain"
    bl_label = "Neural Volume from Fluid Domain"
    bl_options = {"REGISTER", "UNDO"}

    wait: bpy.props.BoolProperty(**WAIT)

    @classmethod
    def poll(cls, context):
        return fluid_domain(context.active_object) is not None

    def invoke(self, context, event):
        self.wait = False
        return self.execute(context)

    @reports_errors
    def execute(self, context):
        domain = context.active_object
        d = fluid_domain(domain)
        why = ("is not a gas domain (only smoke and fire have a density grid)" if d.domain_type != "GAS" else
               "caches its data in another format than OpenVDB" if d.cache_data_format != "OPENVDB" else
               "uses an adaptive domain (its cached grid moves from frame to frame)" if d.use_adaptive_domain else "")
        if why:
            raise NeuvolError(f"{domain.name}: the fluid domain {why}")
        folder = bpy.path.abspath(d.cache_directory, library=domain.library)
        pattern = fluid_cache_pattern(folder)
        if pattern is None:
            raise NeuvolError(f"{folder}: no baked fluid_data_####.vdb files in its data folder (bake the domain first)")
        frames = [n for n in sorted(pattern.matches()) if d.cache_frame_start <= n <= d.cache_frame_end]
        if len(frames) < 2:
            raise NeuvolError(f"{pattern.text()}: {len(frames)} baked frame(s) between the domain's cache start "
                              f"{d.cache_frame_start} and end {d.cache_frame_end}; a sequence needs two")
        cells = np.array(domain.matrix_world) @ fluid_cell_to_object(*_mesh_bounds(domain), domain.scale,
                                                                     d.resolution_max)
        uid, offset = domain.session_uid, float(-d.cache_frame_offset)  # the domain shows cache frame f - offset at f

        def place(box) -> str:
            domain = next((o for o in bpy.data.objects if o.session_uid == uid), None)
            if domain is None:
                raise NeuvolError(f"{pattern.text()}: its fluid domain was deleted while the frames were read")
            obj = create_neural_object(bpy.context, domain.name + " neural",
                                       normalised_to_world(box.dims, fluid_index_to_world(box.index_to_world, cells)))
            _record_sequence(obj, pattern.text(), box)
            obj[OFFSET_KEY] = offset
            obj.neuvol.original = domain
            return f"Imported {obj.name}: {len(box.frames)} cached frames ({obj.neuvol.source_frames})"

        return jobs.run(scan_job(domain.name, pattern.text(), frames, place, grid=DEFAULT_GRID), self, context)


def fluid_domain(obj):
    """The Fluid modifier's domain settings of a domain object, else None."""
    if obj is None:
        return None
    for modifier in obj.modifiers:
        if modifier.type == "FLUID" and modifier.fluid_type == "DOMAIN":
            return modifier.domain_settings
    return None


def _mesh_bounds(obj) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and maximum corner of the object's own mesh (what Blender splits into fluid cells)."""
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float64)
    obj.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    return co.min(axis=0), co.max(axis=0)


CLASSES = (NEUVOL_OT_import_volume, NEUVOL_OT_from_volume_object, NEUVOL_OT_from_fluid_domain)


def menu_import(self, context):
    self.layout.operator(NEUVOL_OT_import_volume.bl_idname, text="Neural Volume (.raw/.npy/.vdb/.nvol)")


def register() -> None:
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
