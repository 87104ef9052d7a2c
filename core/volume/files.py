"""Reading and writing volumes: Open SciVis .raw, numpy .npy and .npz, and OpenVDB .vdb.

Every file a user hands us passes through here, so this is where user mistakes become one-line
`NeuvolError`s that name the file, before a bad array reaches the trainer. Layout conventions
(docs: /work/shared/docs/conventions.md): arrays are (Z, Y, X), x fastest; OpenVDB index
(i, j, k) is (x, y, z). OpenVDB is optional and found without importing bpy (see
`import_openvdb`), so core stays usable outside Blender.

A `.npz` holds a whole `Volume`: the array plus its placement (`index_to_world`), grid name and
the file it came from, so a volume read with OpenVDB in one process (Blender) reaches another
(the training process, which may have no OpenVDB) unchanged. It is loaded without pickles.
"""
from __future__ import annotations

import glob
import importlib
import importlib.util
import os
import re
import struct
import sys
import zipfile
from pathlib import Path
from types import ModuleType
from typing import Sequence, Union

import numpy as np

from ..errors import NeuvolError
from ..util.atomic import atomic_write
from .volume import DEFAULT_GRID, Volume

EXTENSIONS = (".raw", ".npy", ".npz", ".vdb")
"""The volume file types neuvol reads and writes."""

DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name) for name in ("uint8", "uint16", "int16", "float32", "float64")
}
"""The source dtypes neuvol accepts, by the names the Open SciVis file names use."""

_RAW_NAME = re.compile(r"^(?P<name>.*?)_?(?P<x>\d+)x(?P<y>\d+)x(?P<z>\d+)(?:_(?P<dtype>[A-Za-z0-9]+))?$",
                       re.IGNORECASE)

PathLike = Union[str, os.PathLike]

_OPENVDB_MISSING = (
    "reading/writing .vdb needs OpenVDB, and this Python has no OpenVDB module (outside Blender, "
    "install Blender's bpy module: pip install bpy==5.0.1)"
)


def parse_raw_name(path: PathLike) -> tuple[tuple[int, int, int], np.dtype] | None:
    """((X, Y, Z), dtype) from an Open SciVis name like bonsai_256x256x256_uint8.raw.

    None when the name does not carry both dims and a known dtype; `read_volume` then says which
    part is missing.
    """
    dims, dtype_name = _split_raw_name(Path(path))
    if dims is None or dtype_name is None or dtype_name not in DTYPES:
        return None
    return dims, DTYPES[dtype_name]


def _split_raw_name(path: Path) -> tuple[tuple[int, int, int] | None, str | None]:
    match = _RAW_NAME.match(path.stem)
    if match is None:
        return None, None
    dims = (int(match["x"]), int(match["y"]), int(match["z"]))
    dtype = match["dtype"].lower() if match["dtype"] else None
    return dims, dtype


def _dataset_name(path: Path) -> str:
    match = _RAW_NAME.match(path.stem)
    return match["name"] if match is not None and match["name"] else path.stem


def import_openvdb(path: PathLike | None = None) -> ModuleType:
    """The openvdb module: an installed one, else the copy bundled in Blender's bpy wheel.

    bpy ships openvdb in `bpy/<version>/python/lib/pythonX.Y/site-packages/`; we locate the bpy
    package with find_spec (which does not import it: importing bpy starts Blender) and import
    openvdb from there. `path`: the file wanted, named in the error when there is no OpenVDB.
    """
    for name in ("openvdb", "pyopenvdb"):  # Blender before 4.4 names its module pyopenvdb
        try:
            return importlib.import_module(name)
        except ImportError:
            pass
    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        pyver = f"python{sys.version_info.major}.{sys.version_info.minor}"
        for bpy_dir in spec.submodule_search_locations:
            pattern = os.path.join(bpy_dir, "*", "python", "lib", pyver, "site-packages", "openvdb*")
            for module_file in sorted(glob.glob(pattern), reverse=True):
                site = os.path.dirname(module_file)
                if site not in sys.path:
                    sys.path.append(site)
                try:
                    return importlib.import_module("openvdb")
                except ImportError:
                    continue
    raise NeuvolError(f"{path}: {_OPENVDB_MISSING}" if path is not None else _OPENVDB_MISSING)


# ----------------------------------------------------------------------------------- reading


def read_volume(
    path: PathLike,
    *,
    shape: Sequence[int] | None = None,
    dtype: str | np.dtype | None = None,
    byteorder: str = "little",
    grid: str | None = None,
    voxel_size: float | Sequence[float] | None = None,
    allow_empty: bool = False,
) -> Volume:
    """Load a volume file, checked, into a `Volume` in its source dtype.

    shape is (X, Y, Z) and, with dtype and byteorder, only applies to .raw (where it overrides
    the name); grid only to .vdb; voxel_size (scalar or per axis) only to .raw/.npy, whose
    index_to_world is then diag(voxel_size) (voxel (0, 0, 0)'s centre at the origin). A .vdb
    keeps its own transform. allow_empty: a VDB grid without active voxels gives a 0x0x0 volume
    (with its transform) instead of an error, for sequence frames before anything is emitted.
    """
    p = Path(path)
    if not p.exists():
        raise NeuvolError(f"{p}: file does not exist")
    if not p.is_file():
        raise NeuvolError(f"{p}: not a file")
    ext = p.suffix.lower()
    if ext not in EXTENSIONS:
        raise NeuvolError(f"{p}: unknown volume file extension '{p.suffix}' (known: {', '.join(EXTENSIONS)})")
    if ext != ".raw":
        for option, value in (("shape", shape), ("dtype", dtype)):
            if value is not None:
                raise NeuvolError(f"{p}: {option}= applies only to .raw files")
        if byteorder != "little":
            raise NeuvolError(f"{p}: byteorder= applies only to .raw files")
    if ext != ".vdb" and grid is not None:
        raise NeuvolError(f"{p}: grid= applies only to .vdb files")
    if ext in (".vdb", ".npz") and voxel_size is not None:
        raise NeuvolError(f"{p}: voxel_size= does not apply to {ext} files (they carry their own transform)")

    if ext == ".vdb":
        volume = _read_vdb(p, grid, allow_empty)
    elif ext == ".npz":
        volume = _read_npz(p, allow_empty)
    else:
        data = _read_raw(p, shape, dtype, byteorder) if ext == ".raw" else _read_npy(p)
        volume = Volume(data=data, index_to_world=_scale_matrix(p, voxel_size), source=str(p),
                        grid_name=_dataset_name(p))
    _check_finite(p, volume.data)
    return volume


def _source_dtype(p: Path, dtype: str | np.dtype) -> np.dtype:
    try:
        name = np.dtype(dtype).name
    except TypeError:
        name = str(dtype)
    if name not in DTYPES:
        raise NeuvolError(f"{p}: unknown dtype '{name}' (known: {', '.join(DTYPES)})")
    return DTYPES[name]


def _read_raw(p: Path, shape: Sequence[int] | None, dtype: str | np.dtype | None,
              byteorder: str) -> np.ndarray:
    name_dims, name_dtype = _split_raw_name(p)
    if shape is None:
        if name_dims is None:
            raise NeuvolError(f"{p}: no dims (NAME_XxYxZ_DTYPE.raw) in the file name and no shape given")
        shape = name_dims
    if dtype is None:
        if name_dtype is None:
            raise NeuvolError(f"{p}: no dtype (NAME_XxYxZ_DTYPE.raw) in the file name and no dtype given")
        dtype = name_dtype
    dims = _check_dims(p, shape)
    source = _source_dtype(p, dtype)
    if byteorder not in ("little", "big"):
        raise NeuvolError(f"{p}: byteorder must be 'little' or 'big', not '{byteorder}'")
    file_dtype = source.newbyteorder("<" if byteorder == "little" else ">")
    expected = int(np.prod(dims)) * source.itemsize
    actual = p.stat().st_size
    if actual < expected:
        raise NeuvolError(f"{p}: truncated: {_dims_text(dims)} {source.name} needs "
                          f"{expected} bytes, the file has {actual}")
    if actual != expected:
        raise NeuvolError(f"{p}: file size does not match {_dims_text(dims)} {source.name}: "
                          f"expected {expected} bytes, the file has {actual}")
    # Mapped, not read: a 1024^3 scan costs page cache, not a private copy, and training reads it
    # in place (copy-on-write, so a caller writing into the array never touches the file).
    data = np.memmap(p, dtype=file_dtype, mode="c", shape=(dims[2], dims[1], dims[0]))
    return data if file_dtype == source else data.astype(source)


def _check_dims(p: Path, shape: Sequence[int]) -> tuple[int, int, int]:
    dims = tuple(int(n) for n in shape)
    if len(dims) != 3 or min(dims) < 1:
        raise NeuvolError(f"{p}: shape must be three positive voxel counts (X, Y, Z), got {tuple(shape)}")
    return dims  # type: ignore[return-value]


def _read_npy(p: Path) -> np.ndarray:
    try:
        data = np.load(p, allow_pickle=False, mmap_mode="c")  # mapped, as .raw is
    except ValueError as exc:
        reason = "holds Python objects, which are not loaded" if "pickle" in str(exc) else \
            f"truncated or not a valid .npy file ({_one_line(exc)})"
        raise NeuvolError(f"{p}: {reason}") from None
    except (EOFError, OSError) as exc:
        raise NeuvolError(f"{p}: truncated or not a valid .npy file ({_one_line(exc)})") from None
    if data.ndim != 3:
        raise NeuvolError(f"{p}: expected a 3D (Z, Y, X) array, got {data.ndim}D shape {data.shape}")
    source = _source_dtype(p, data.dtype)
    return np.ascontiguousarray(data.astype(source, copy=False))


_NPZ_ARRAYS = {"data", "index_to_world", "grid_name", "source"}


def _read_npz(p: Path, allow_empty: bool) -> Volume:
    """A Volume written by `write_volume(... .npz)`. Each member's size is checked against its
    header before numpy allocates it, so a damaged or hostile file cannot claim gigabytes."""
    try:
        with zipfile.ZipFile(p) as archive:
            members = {name.removesuffix(".npy"): archive.getinfo(name) for name in archive.namelist()}
            missing = sorted({"data", "index_to_world"} - set(members))
            if missing:
                raise NeuvolError(f"{p}: not a neuvol volume (.npz without {', '.join(missing)})")
            arrays = {}
            for name in sorted(_NPZ_ARRAYS & set(members)):
                with archive.open(members[name]) as f:
                    version = np.lib.format.read_magic(f)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, fortran, dtype = read_header(f)
                    if dtype.hasobject:
                        raise NeuvolError(f"{p}: holds Python objects, which are not loaded")
                    if members[name].file_size != f.tell() + int(np.prod(shape)) * dtype.itemsize:
                        raise NeuvolError(f"{p}: damaged .npz ('{name}' does not match its size)")
                    raw = f.read()
                    arrays[name] = np.frombuffer(raw, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as exc:
        raise NeuvolError(f"{p}: truncated or not a valid .npz file ({_one_line(exc)})") from None
    data = arrays["data"]
    if data.ndim != 3:
        raise NeuvolError(f"{p}: expected a 3D (Z, Y, X) array, got {data.ndim}D shape {data.shape}")
    if data.size == 0 and not allow_empty:
        raise NeuvolError(f"{p}: the volume is empty (0 voxels)")
    matrix = np.asarray(arrays["index_to_world"], dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise NeuvolError(f"{p}: index_to_world must be 16 finite numbers")
    text = {k: str(arrays[k]) if k in arrays and arrays[k].dtype.kind == "U" and arrays[k].ndim == 0 else None
            for k in ("grid_name", "source")}
    source = _source_dtype(p, data.dtype)
    return Volume(data=np.ascontiguousarray(data.astype(source)), index_to_world=matrix,
                  source=text["source"] or str(p), grid_name=text["grid_name"] or _dataset_name(p))


def _scale_matrix(p: Path, voxel_size: float | Sequence[float] | None) -> np.ndarray:
    matrix = np.eye(4)
    if voxel_size is None:
        return matrix
    size = np.broadcast_to(np.asarray(voxel_size, dtype=np.float64), (3,)) \
        if np.ndim(voxel_size) == 0 else np.asarray(voxel_size, dtype=np.float64)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise NeuvolError(f"{p}: voxel_size must be one or three positive numbers, got {voxel_size}")
    matrix[:3, :3] = np.diag(size)
    return matrix


def _check_finite(p: Path, data: np.ndarray) -> None:
    if data.dtype.kind != "f":
        return
    slabs = [data[z:z + 16] for z in range(0, data.shape[0], 16)]  # no full-size mask of a large scan
    bad = data.size - sum(int(np.count_nonzero(np.isfinite(s))) for s in slabs)
    if bad:
        nan = sum(int(np.count_nonzero(np.isnan(s))) for s in slabs)
        raise NeuvolError(f"{p}: {bad} of {data.size} values are not finite ({nan} NaN, {bad - nan} Inf)")


def _dims_text(dims: Sequence[int]) -> str:
    return "x".join(str(n) for n in dims)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# --------------------------------------------------------------------------------- OpenVDB


_VDB_MAGIC = 0x56444220


def _check_vdb_layout(p: Path) -> None:
    """Walk the VDB header and grid descriptors, checking every offset lies inside the file.

    OpenVDB trusts the lengths it reads: a truncated file can make it allocate gigabytes and get
    the whole process (Blender included) killed instead of raising. The descriptors carry each
    grid's end offset, so a few hundred bytes of parsing catch truncation first.
    """
    size = p.stat().st_size
    with open(p, "rb") as f:
        def take(n: int) -> bytes:
            if n < 0 or f.tell() + n > size:
                raise NeuvolError(f"{p}: truncated VDB file ({size} bytes)")
            return f.read(n)

        def u32() -> int:
            return struct.unpack("<I", take(4))[0]

        def skip_string() -> None:
            take(u32())

        if size < 8 or struct.unpack("<q", take(8))[0] != _VDB_MAGIC:
            raise NeuvolError(f"{p}: not an OpenVDB file")
        version = u32()
        if version < 211:
            # Before file format 211 the version was major, minor, patch and the header had no
            # library version, offsets flag or ASCII uuid; such files are left to OpenVDB.
            return
        take(8)  # library major, minor
        has_offsets = version < 212 or take(1) != b"\0"
        if 220 <= version < 222:
            take(1)  # file-wide compression flag
        take(36 if version >= 218 else 16)  # uuid
        for _ in range(u32()):  # file metadata: name, type name, sized value
            skip_string()
            skip_string()
            take(u32())
        if not has_offsets:
            return
        for _ in range(u32()):  # grid descriptors, each followed by its grid
            skip_string()  # unique name
            skip_string()  # grid type
            if version >= 216:
                skip_string()  # instance parent
            grid_pos, block_pos, end_pos = struct.unpack("<3q", take(24))
            if not (f.tell() <= grid_pos <= block_pos <= end_pos):
                raise NeuvolError(f"{p}: damaged VDB file (inconsistent grid offsets)")
            if end_pos > size:
                raise NeuvolError(f"{p}: truncated VDB file: a grid ends at byte {end_pos}, "
                                  f"the file has {size}")
            f.seek(end_pos)


def _grid_kind(vdb: ModuleType, grid) -> np.dtype | None:
    if isinstance(grid, vdb.FloatGrid):
        return np.dtype(np.float32)
    if isinstance(grid, vdb.DoubleGrid):
        return np.dtype(np.float64)
    return None


def _read_vdb(p: Path, grid_name: str | None, allow_empty: bool = False) -> Volume:
    vdb = import_openvdb(p)
    _check_vdb_layout(p)
    try:
        headers = vdb.readAllGridMetadata(str(p))
    except Exception as exc:  # OpenVDB raises OSError, RuntimeError, MemoryError, ... for damage
        raise NeuvolError(f"{p}: unreadable VDB file ({_one_line(exc)})") from None
    available = ", ".join(f"'{g.name}' ({g.valueTypeName})" for g in headers) or "none"
    scalar = [g for g in headers if _grid_kind(vdb, g) is not None]
    if grid_name is None:
        named = [g for g in scalar if g.name == DEFAULT_GRID]
        if named:
            chosen = named[0]
        elif len(scalar) == 1:
            chosen = scalar[0]
        else:
            what = "several float grids and none named 'density'" if scalar else "no float grid"
            raise NeuvolError(f"{p}: {what}; pick one with grid= (grids: {available})")
    else:
        named = [g for g in headers if g.name == grid_name]
        if not named:
            raise NeuvolError(f"{p}: no grid named '{grid_name}' (grids: {available})")
        chosen = named[0]
        if _grid_kind(vdb, chosen) is None:
            raise NeuvolError(f"{p}: grid '{grid_name}' holds {chosen.valueTypeName} values; "
                              f"only float and double grids are volumes (grids: {available})")
    try:
        grid = vdb.read(str(p), chosen.name)
    except Exception as exc:
        raise NeuvolError(f"{p}: unreadable VDB grid '{chosen.name}' ({_one_line(exc)})") from None
    if grid.activeVoxelCount() == 0 and not allow_empty:
        raise NeuvolError(f"{p}: grid '{grid.name}' is empty (no active voxels)")
    if not grid.transform.isLinear:
        raise NeuvolError(f"{p}: grid '{grid.name}' has a non-linear (frustum) transform; "
                          f"only linear transforms are supported")
    if grid.activeVoxelCount() == 0:  # a sequence frame before the emitter starts: no voxels at all
        return Volume(data=np.zeros((0, 0, 0), dtype=_grid_kind(vdb, grid)),
                      index_to_world=_vdb_index_to_world(grid), source=str(p), grid_name=grid.name)
    return Volume(data=_dense_active_box(grid, _grid_kind(vdb, grid)),
                  index_to_world=_vdb_index_to_world(grid), source=str(p), grid_name=grid.name)


def _dense_active_box(grid, dtype: np.dtype) -> np.ndarray:
    """The active-voxel bounding box as a dense (Z, Y, X) array, background where inactive.

    copyToArray copies inactive values too, and a grid may keep non-background values in
    inactive voxels or tiles; those are reset. Walking the inactive values costs time in
    proportion to the inactive voxels inside leaves, not to the whole box.
    """
    lo, hi = (np.array(c, dtype=np.int64) for c in grid.evalActiveVoxelBoundingBox())
    dims = hi - lo + 1
    box = np.empty(tuple(int(n) for n in dims), dtype=dtype)  # (X, Y, Z): OpenVDB's (i, j, k)
    grid.copyToArray(box, ijk=tuple(int(c) for c in lo))
    background = grid.background
    for item in grid.citerOffValues():
        if item.value == background:
            continue
        a = np.maximum(np.array(item.min) - lo, 0)
        b = np.minimum(np.array(item.max) - lo, dims - 1)
        if np.all(a <= b):
            box[a[0]:b[0] + 1, a[1]:b[1] + 1, a[2]:b[2] + 1] = background
    return np.ascontiguousarray(box.transpose(2, 1, 0))


def _vdb_index_to_world(grid) -> np.ndarray:
    """Our index_to_world (column vectors, our (0, 0, 0) = the active box's min voxel).

    OpenVDB's matrices act on row vectors; probing indexToWorld at the box corner and one step
    along each axis gives the affine map without depending on that convention.
    """
    lo = np.array(grid.evalActiveVoxelBoundingBox()[0], dtype=np.float64)
    to_world = grid.transform.indexToWorld
    origin = np.array(to_world(tuple(lo)), dtype=np.float64)
    matrix = np.eye(4)
    for axis in range(3):
        step = lo.copy()
        step[axis] += 1.0
        matrix[:3, axis] = np.array(to_world(tuple(step)), dtype=np.float64) - origin
    matrix[:3, 3] = origin
    return matrix


# ----------------------------------------------------------------------------------- writing


def write_volume(
    path: PathLike,
    data_or_volume: Volume | np.ndarray,
    *,
    index_to_world: np.ndarray | None = None,
    grid_name: str = DEFAULT_GRID,
) -> None:
    """Write a (Z, Y, X) volume atomically: an existing file is replaced whole or left untouched.

    .raw: little-endian, x fastest, dtype kept (a NAME_XxYxZ_DTYPE name must match the data).
    .npy: the array as is. .npz: the array with its index_to_world, grid name and source (the
    Volume's, so `read_volume` gives the same Volume back). .vdb: one FOG_VOLUME grid, FloatGrid (DoubleGrid for float64; other
    dtypes become float32), background 0 (zero voxels are inactive, so reading back yields the
    nonzero voxels' bounding box, with a matching transform), transform = index_to_world
    (default: the Volume's, else identity).
    """
    p = Path(path)
    if isinstance(data_or_volume, Volume):
        data = np.asarray(data_or_volume.data)
        if index_to_world is None:
            index_to_world = data_or_volume.index_to_world
    else:
        data = np.asarray(data_or_volume)
    ext = p.suffix.lower()
    if ext not in EXTENSIONS:
        raise NeuvolError(f"{p}: unknown volume file extension '{p.suffix}' (known: {', '.join(EXTENSIONS)})")
    if data.ndim != 3:
        raise NeuvolError(f"{p}: can only write a 3D (Z, Y, X) array, got {data.ndim}D shape {data.shape}")
    if not p.parent.is_dir():
        raise NeuvolError(f"{p}: directory {p.parent} does not exist")
    if p.is_dir():
        raise NeuvolError(f"{p}: is a directory")

    if ext == ".vdb":
        vdb = import_openvdb(p)
        grid = _make_grid(vdb, p, data, index_to_world, grid_name)
        atomic_write(p, lambda tmp: vdb.write(str(tmp), grids=[grid]))
        return
    source = _source_dtype(p, data.dtype)
    if ext == ".raw":
        dims, name_dtype = _split_raw_name(p)
        shape = (data.shape[2], data.shape[1], data.shape[0])
        if dims is not None and dims != shape:
            raise NeuvolError(f"{p}: the file name says {_dims_text(dims)} "
                              f"but the data is {_dims_text(shape)}")
        if name_dtype is not None and name_dtype != source.name:
            raise NeuvolError(f"{p}: the file name says {name_dtype} but the data is {source.name}")
        payload = np.ascontiguousarray(data, dtype=source.newbyteorder("<"))
        atomic_write(p, lambda tmp: _write_bytes(tmp, payload))
    elif ext == ".npz":
        source_name = data_or_volume.source if isinstance(data_or_volume, Volume) else ""
        matrix = np.eye(4) if index_to_world is None else np.asarray(index_to_world, dtype=np.float64)
        arrays = {"data": np.ascontiguousarray(data, dtype=source), "index_to_world": matrix,
                  "grid_name": np.array(grid_name), "source": np.array(source_name)}
        atomic_write(p, lambda tmp: _write_npz(tmp, arrays))
    else:
        atomic_write(p, lambda tmp: _write_npy(tmp, data))


def _make_grid(vdb: ModuleType, p: Path, data: np.ndarray, index_to_world: np.ndarray | None,
               grid_name: str):
    matrix = np.eye(4) if index_to_world is None else np.asarray(index_to_world, dtype=np.float64)
    if (matrix.shape != (4, 4) or not np.all(np.isfinite(matrix))
            or not np.allclose(matrix[3], (0, 0, 0, 1)) or abs(np.linalg.det(matrix[:3, :3])) < 1e-300):
        raise NeuvolError(f"{p}: index_to_world must be an invertible affine 4x4 matrix")
    if data.dtype == np.float64:
        grid = vdb.DoubleGrid(0.0)
    else:
        grid = vdb.FloatGrid(0.0)
        data = data.astype(np.float32, copy=False)
    # copyFromArray wants OpenVDB's (i, j, k) = (x, y, z) order, C-contiguous: a strided view is
    # copied wrongly without an error.
    grid.copyFromArray(np.ascontiguousarray(data.transpose(2, 1, 0)))
    grid.transform = vdb.createLinearTransform(matrix=matrix.T.tolist())  # row-vector convention
    grid.name = grid_name
    grid.gridClass = vdb.GridClass.FOG_VOLUME
    return grid


def _write_bytes(tmp: Path, payload: np.ndarray) -> None:
    with open(tmp, "wb") as f:
        f.write(payload.tobytes())


def _write_npy(tmp: Path, data: np.ndarray) -> None:
    with open(tmp, "wb") as f:  # a file object: np.save would append .npy to a bare name
        np.save(f, data, allow_pickle=False)


def _write_npz(tmp: Path, arrays: dict[str, np.ndarray]) -> None:
    with open(tmp, "wb") as f:  # uncompressed: a hand-over file, read once, soon deleted
        np.savez(f, **arrays)
