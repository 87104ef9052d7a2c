"""Import operators: a volume file or an existing Volume object becomes a neural-volume object.

The original stays visible as a native Volume object (parented to the neural one) until the
asset exists; raw/npy data (voxel size 1, no placement of its own) is scaled to `size` and centred
at the 3D cursor, a VDB keeps its own transform, an .nvol asset its stored one.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper

from .objects import create_neural_object, native_volume_object
from .package import user_dir
from .placement import fitted_index_to_world, unit_index_to_world
from .properties import DTYPES
from .reporting import reports_errors


def _relpath(path: str) -> str:
    return bpy.path.relpath(path) if bpy.data.filepath else path


def _record_source(obj, path: str, volume, grid: str) -> None:
    s = obj.neuvol
    s.source_path = _relpath(path)
    s.source_grid = grid
    s.source_dims = volume.dims
    dtype = str(volume.data.dtype)
    s.source_dtype = dtype if dtype in {d[0] for d in DTYPES} else "float32"
    s.original_bytes = float(volume.nbytes)


def write_preview_vdb(volume, name: str) -> str:
    """The original as a VDB in the unit box, in the user cache, for a native Volume object."""
    from ..core.volume import Volume
    from ..core.volume_io import write_volume

    target = user_dir("cache") / f"{bpy.path.clean_name(name)}_{volume.dims[0]}x{volume.dims[1]}x{volume.dims[2]}.vdb"
    data = np.asarray(volume.data, dtype=np.float32)
    write_volume(str(target), Volume(data, index_to_world=unit_index_to_world(volume.dims), grid_name="density"))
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
    """Import a volume (.raw, .npy, .vdb) or a neural asset (.nvol) as a neural-volume object"""

    bl_idname = "neuvol.import_volume"
    bl_label = "Import Volume"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.raw;*.npy;*.vdb;*.nvol", options={"HIDDEN"})
    dims: bpy.props.IntVectorProperty(name="Dimensions", size=3, min=0, default=(0, 0, 0),
                                      description="Voxels in x, y, z of a .raw file; 0 = from the file name NAME_XxYxZ_DTYPE.raw")
    dtype: bpy.props.EnumProperty(name="Type", items=[("auto", "From Name", "From the file name")] + DTYPES,
                                  default="auto", description="Voxel type of a .raw file")
    grid: bpy.props.StringProperty(name="Grid", description="VDB grid to import; empty = the first")
    size: bpy.props.FloatProperty(name="Size", default=2.0, min=1e-6, unit="LENGTH",
                                  description="Longest side of a .raw/.npy volume in scene units")
    show_original: bpy.props.BoolProperty(name="Show Original", default=True,
                                          description="Show the original as a native Volume object")

    def check(self, context):
        """File browser: prefill dims/type from a NAME_XxYxZ_DTYPE.raw name."""
        from ..core.volume_io import parse_raw_name

        parsed = parse_raw_name(self.filepath) if self.filepath.lower().endswith(".raw") else None
        if parsed is None:
            return False
        dims, dtype = parsed
        changed = tuple(self.dims) != tuple(dims) or self.dtype != str(dtype)
        self.dims, self.dtype = dims, str(dtype)
        return changed

    @reports_errors
    def execute(self, context):
        from ..core.errors import NeuvolError

        path = bpy.path.abspath(self.filepath)
        if not os.path.isfile(path):
            raise NeuvolError(f"{path}: no such file")
        ext = Path(path).suffix.lower()
        name = re.sub(r"_\d+x\d+x\d+_[a-z0-9]+$", "", Path(path).stem) or Path(path).stem  # fuel_64x33x32_uint8 -> fuel
        if ext == ".nvol":
            obj = self._import_asset(context, path, name)
        elif ext == ".vdb":
            obj = self._import_vdb(context, path, name)
        elif ext in (".raw", ".npy"):
            obj = self._import_array(context, path, name)
        else:
            raise NeuvolError(f"{path}: unsupported file type {ext!r} (expected .raw, .npy, .vdb or .nvol)")
        self.report({"INFO"}, f"Imported {obj.name} ({obj.neuvol.source_dims[0]}x{obj.neuvol.source_dims[1]}x{obj.neuvol.source_dims[2]})")
        return {"FINISHED"}

    def _import_array(self, context, path, name):
        from ..core.volume import Volume
        from ..core.volume_io import read_volume

        shape = tuple(self.dims) if all(self.dims) else None
        dtype = None if self.dtype == "auto" else self.dtype
        source = read_volume(path, shape=shape, dtype=dtype)
        placed = Volume(source.data, index_to_world=fitted_index_to_world(source.dims, self.size, context.scene.cursor.location))
        obj = create_neural_object(context, name, placed.normalised_to_world())
        _record_source(obj, path, source, "")
        if self.show_original:
            obj.neuvol.original = native_volume_object(context, f"{name} original", write_preview_vdb(source, name),
                                                       obj, in_unit_box=True)
        return obj

    def _import_vdb(self, context, path, name):
        from ..core.volume_io import read_volume

        source = read_volume(path, grid=self.grid or None)
        obj = create_neural_object(context, name, source.normalised_to_world())
        _record_source(obj, path, source, source.grid_name)
        if self.show_original:
            original = native_volume_object(context, f"{name} original", path, obj, in_unit_box=False)
            original.data.display.density = 1.0
            obj.neuvol.original = original
        return obj

    def _import_asset(self, context, path, name):
        from ..core.asset import load_asset

        asset = load_asset(path)
        obj = create_neural_object(context, name, asset.normalised_to_world())
        obj.neuvol.asset_path = _relpath(path)
        obj.neuvol.source_dims = asset.dims
        apply_asset_stats(obj, asset, os.path.getsize(path))
        return obj


class NEUVOL_OT_from_volume_object(bpy.types.Operator):
    """Make a neural-volume object from the active Volume object (its VDB file and active grid)"""

    bl_idname = "neuvol.from_volume_object"
    bl_label = "Neural Volume from Volume Object"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "VOLUME"

    @reports_errors
    def execute(self, context):
        from ..core.errors import NeuvolError
        from ..core.volume_io import read_volume

        original = context.active_object
        volume = original.data
        if volume.packed_file is not None or not volume.filepath:
            raise NeuvolError(f"{original.name}: the volume has no VDB file on disk (unpack it first)")
        path = bpy.path.abspath(volume.filepath)
        volume.grids.load()
        grid = volume.grids[volume.grids.active_index].name if len(volume.grids) else ""
        source = read_volume(path, grid=grid or None)
        n2w = np.array(original.matrix_world) @ source.normalised_to_world()
        obj = create_neural_object(context, original.name + " neural", n2w)
        _record_source(obj, path, source, source.grid_name)
        obj.neuvol.original = original
        return {"FINISHED"}


CLASSES = (NEUVOL_OT_import_volume, NEUVOL_OT_from_volume_object)


def menu_import(self, context):
    self.layout.operator(NEUVOL_OT_import_volume.bl_idname, text="Neural Volume (.raw/.npy/.vdb/.nvol)")
