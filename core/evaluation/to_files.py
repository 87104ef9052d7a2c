"""Decoding an asset into volume files: one file, or one file per frame of a sequence asset.

`neuvol decode` and Blender's "Decode to Volume" both write through `write_decoded`. A set of
frames is written all or nothing: each frame goes to a staging folder beside its target, and the
files are moved into place only after every frame decoded, so a failure half-way (a full disk,
Ctrl-C) leaves earlier files as they were instead of a sequence mixing two decodes. A farm's
frame-by-frame decode (`neuvol decode --frames`) calls it once per frame instead, and
`decoded_file_problem` tells which frames a rerun can skip.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from ..asset.format import Asset
from ..errors import NeuvolError
from ..volume.files import EXTENSIONS, read_volume, write_volume
from ..volume.volume import DEFAULT_GRID, Volume
from .evaluator import decode_normalised


def box_index_to_world(asset: Asset, dims: tuple[int, int, int]) -> np.ndarray:
    """index_to_world of a `dims` grid that covers the asset's box: any decode resolution lands
    where the source was."""
    n = np.asarray(dims, dtype=np.float64)
    u_from_index = np.eye(4)
    u_from_index[:3, :3] = np.diag(1.0 / n)
    u_from_index[:3, 3] = 0.5 / n
    return np.asarray(asset.normalised_to_world()) @ u_from_index


def write_decoded(asset: Asset, outputs: list[tuple[Path, float | None]], dims: tuple[int, int, int] | None = None,
                  *, dtype: str = "float32", normalised: bool = False, index_to_world: np.ndarray | None = None,
                  grid_name: str = DEFAULT_GRID, sampler=None,
                  progress: Callable[[int, int], None] | None = None, write: Callable | None = None) -> None:
    """Decode the asset at each (file, time) and write the files (.raw, .npy, .vdb).

    normalised: values 0..1 over the source's range (what a Blender Principled Volume reads)
    instead of source units. index_to_world: the files' transform; default the asset's box at
    `dims`. Integer dtypes are rounded and clipped. sampler: what evaluates the network
    (core/backends.PointSampler for --device; default the CPU evaluator), built once for all
    frames. progress(done, total) runs after each frame. write(path, volume, grid_name=) writes
    each file (`write_volume`; Blender's add-on hands it to the main thread, where OpenVDB is safe).
    """
    dims = tuple(int(d) for d in (dims or asset.dims))
    write = write or write_volume
    outputs = [(Path(path), time) for path, time in outputs]
    check_outputs([path for path, _ in outputs])
    to_world = box_index_to_world(asset, dims) if index_to_world is None else np.asarray(index_to_world)
    staging: dict[Path, Path] = {}
    staged: list[tuple[Path, Path]] = []
    try:
        for i, (path, time) in enumerate(outputs):
            if path.parent not in staging:
                try:
                    staging[path.parent] = Path(tempfile.mkdtemp(prefix=".neuvol-decode-", dir=path.parent))
                except OSError as e:
                    raise NeuvolError(f"{path}: cannot write into {path.parent} ({e.strerror})") from None
            tmp = staging[path.parent] / path.name
            try:
                data = _values(asset, dims, time, dtype, normalised, sampler)
                write(tmp, Volume(data, to_world), grid_name=grid_name)
            except NeuvolError as e:  # name the target, not the staging folder
                raise NeuvolError(str(e).replace(str(tmp), str(path))) from None
            staged.append((tmp, path))
            if progress is not None:
                progress(i + 1, len(outputs))
        for tmp, path in staged:
            try:
                os.replace(tmp, path)
            except OSError as e:
                raise NeuvolError(f"{path}: cannot replace it ({e.strerror})") from None
    finally:
        for folder in staging.values():
            shutil.rmtree(folder, ignore_errors=True)


def check_outputs(paths: list[Path]) -> None:
    """Refuse files that cannot be written as volumes, before anything is decoded."""
    for path in paths:
        if path.suffix.lower() not in EXTENSIONS:
            raise NeuvolError(f"{path}: unknown volume file extension '{path.suffix}' (known: {', '.join(EXTENSIONS)})")
        if not path.parent.is_dir():
            raise NeuvolError(f"{path}: directory {path.parent} does not exist")
        if path.is_dir():
            raise NeuvolError(f"{path}: is a directory, not a volume file")


def decoded_file_problem(path: Path, dims: tuple[int, int, int], dtype: str, index_to_world: np.ndarray) -> str | None:
    """Why `path` is not a whole decode at `dims` in `dtype` as `write_decoded` writes it, or None
    when it is: it must read back (a truncated file does not) with those dims and dtype. A .vdb
    keeps only nonzero voxels as float32 (float64 for float64): its active box must lie inside the
    `dims` grid on the `index_to_world` lattice."""
    path = Path(path)
    raw = path.suffix.lower() == ".raw"
    try:
        v = read_volume(path, shape=dims if raw else None, dtype=dtype if raw else None, allow_empty=True)
    except NeuvolError as e:
        return str(e).removeprefix(f"{path}: ")
    if path.suffix.lower() != ".vdb":
        if v.dims != tuple(dims) or v.data.dtype != np.dtype(dtype):
            return f"{'x'.join(map(str, v.dims))} {v.data.dtype}, not {'x'.join(map(str, dims))} {dtype}"
        return None
    want = np.dtype("float64" if np.dtype(dtype) == np.float64 else "float32")
    if v.data.dtype != want:
        return f"a {v.data.dtype} grid, not {want}"
    m, got = np.asarray(index_to_world, dtype=np.float64), np.asarray(v.index_to_world)
    scale = np.abs(m[:3, :3]).max()
    if not np.allclose(got[:3, :3], m[:3, :3], rtol=1e-5, atol=1e-6 * scale):
        return "its voxels differ from the decode's lattice"
    if v.data.size == 0:
        return None
    lo = np.linalg.solve(m[:3, :3], got[:3, 3] - m[:3, 3])  # its first voxel, in the decode grid's indices
    if not np.allclose(lo, np.rint(lo), atol=1e-3) or (np.rint(lo) < 0).any() \
            or (np.rint(lo) + v.dims > np.asarray(dims)).any():
        return f"its active box does not lie inside the {'x'.join(map(str, dims))} grid"
    return None


def _values(asset: Asset, dims: tuple[int, int, int], time: float | None, dtype: str, normalised: bool,
            sampler) -> np.ndarray:
    data = decode_normalised(asset, dims, time, sampler)
    if not normalised:
        lo, hi = asset.value_range
        data = data * np.float32(hi - lo) + np.float32(lo)
    if np.issubdtype(np.dtype(dtype), np.integer):
        info = np.iinfo(dtype)
        data = np.clip(np.rint(data), info.min, info.max)
    return data.astype(dtype)
