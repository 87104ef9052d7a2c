"""Blender's own rules for volume sequences, and how a neural object's time follows them.

Nothing here imports bpy, so the arithmetic can be checked on its own.

A native Volume sequence (`Volume.is_sequence`, sequence mode Extend or Clip) shows at scene
frame f, while 1 <= f - frame_start + 1 <= frame_duration, the file numbered

    f - frame_start + 1 + frame_offset

where Blender reads the number from the digits right before the file's extension (`name_0001.vdb`;
in `smoke_0001_64x96x64.vdb` it would vary the 64). A neural object shows source frame
f + neuvol_frame_offset (`addon/render/frame_sync.py`), so the two agree at every scene frame when

    neuvol_frame_offset = frame_offset + 1 - frame_start.

Outside its range an Extend sequence holds its first/last file, as the neural object does; Clip
shows nothing there; Repeat and Ping-Pong loops have no neural counterpart.

A Blender fluid cache (`<cache_directory>/data/fluid_data_####.vdb`, numbered by scene frame,
shown at scene frame f as cache frame f - cache_frame_offset) stores grid cell indices times a
voxel size from the origin, not the domain's place: cell (i, j, k) is the domain's cell whose
centre in the domain's object space is p0 + (i + 0.5, j + 0.5, k + 0.5) * cell_size, with p0 the
mesh's minimum corner and the cells splitting the mesh's box into the domain resolution
(Blender's `fluid.cc`: the longest world-space side gets `resolution_max` cells, the others
round(size * scale + 0.5), at least 4).
"""
from __future__ import annotations

import math
import re
from pathlib import Path
import numpy as np

from ...core.volume.sequence import FramePattern

FLUID_DATA = ("data", "fluid_data_", ".vdb")


def blender_frame_pattern(path: str) -> FramePattern | None:
    """The pattern Blender plays a Volume sequence by: the digits right before the extension."""
    p = Path(path)
    m = re.search(r"\d+$", p.stem)
    if m is None:
        return None
    return FramePattern(str(p.parent / p.stem[:m.start()]), len(m[0]), p.suffix)


def plays_natively(pattern: FramePattern) -> bool:
    """Whether Blender can play these files as a Volume sequence: nothing between number and extension."""
    return re.fullmatch(r"\.[A-Za-z0-9]+", pattern.suffix) is not None


def neural_offset(frame_start: int, frame_offset: int) -> int:
    """neuvol_frame_offset that shows, at every scene frame, the file a native sequence shows."""
    return frame_offset + 1 - frame_start


def native_timing(first: int, last: int, offset: float) -> tuple[int, int, int]:
    """(frame_start, frame_offset, frame_duration) of a native sequence of the files first..last
    that shows what a neural object with this neuvol_frame_offset shows (a fractional offset
    to the nearest whole frame, since Blender loads whole files)."""
    shift = math.floor(offset + 0.5)
    return first - shift, first - 1, last - first + 1


def fluid_cache_pattern(folder: str) -> FramePattern | None:
    """The density files of a fluid cache folder (or of its data/ folder), if it holds any."""
    sub, prefix, ext = FLUID_DATA
    base = Path(folder)
    for data in (base / sub, base):
        pattern = FramePattern(str(data / prefix), 4, ext)
        if data.is_dir() and pattern.matches():
            return pattern
    return None


def fluid_cell_to_object(local_min, local_max, scale, resolution_max: int) -> np.ndarray:
    """4x4 from a fluid domain's cell index (centres at integers) to the domain's object space."""
    lo, hi = np.asarray(local_min, dtype=np.float64), np.asarray(local_max, dtype=np.float64)
    size = hi - lo
    world = np.abs(size * np.asarray(scale, dtype=np.float64))
    longest = int(np.argmax(world))  # ties go to the lower axis, as Blender's if-chain does
    per = resolution_max / world[longest]
    res = np.maximum((world * per + 0.5).astype(np.int64), 4)
    res[longest] = resolution_max
    cell = size / res
    m = np.eye(4)
    m[:3, :3] = np.diag(cell)
    m[:3, 3] = lo + 0.5 * cell
    return m


def fluid_index_to_world(vdb_index_to_world: np.ndarray, cell_to_world: np.ndarray) -> np.ndarray:
    """A cache box's index_to_world moved onto its domain: Mantaflow writes cell indices times a
    voxel size with no offset, so the VDB's linear part alone turns its coordinates back into cells."""
    vdb = np.asarray(vdb_index_to_world, dtype=np.float64)
    linear = np.eye(4)
    linear[:3, :3] = vdb[:3, :3]
    return np.asarray(cell_to_world, dtype=np.float64) @ np.linalg.inv(linear) @ vdb
