"""What the training process reads: the neural object's source as it was imported.

A raw or npy source (a file or a sequence of frames) is read by the training process itself.
A VDB source is read here, with the OpenVDB that Blender bundles, and handed over as `.npz`
files (data, placement, grid, original file: `core.volume.files`), one per frame, because the
Training Python is any Python 3.11 with torch and has no OpenVDB of its own. Frames are read
and written one at a time, on the job's worker thread, so a long cache neither fills memory nor
freezes Blender; the hand-over folder is removed when the job ends.
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ...core.errors import NeuvolError
from ...core.volume.files import read_volume, write_volume
from ...core.volume.sequence import FramePattern, find_frames, parse_frames
from ..package import user_dir
from ..scene.storage import resolve


@dataclass
class TrainingInput:
    """The CLI's view of the source, and the hand-over work still to do before it exists."""

    source: str
    frames: str = ""
    shape: tuple[int, int, int] | None = None
    dtype: str = ""
    handover: list[tuple[Path, Path]] = field(default_factory=list)  # (VDB file, .npz to write)
    grid_to_read: str | None = None

    def write_handover(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """Read each VDB with Blender's OpenVDB and write its `.npz` (worker thread; no bpy)."""
        for vdb, npz in self.handover:
            if should_stop():
                return
            volume = read_volume(vdb, grid=self.grid_to_read, allow_empty=bool(self.frames))
            write_volume(npz, volume, grid_name=volume.grid_name)


def training_input(obj, folder: Path) -> TrainingInput:
    """The source of `obj` for a training process, with hand-over files planned in `folder`
    (main thread: reads the object's properties; a missing file or frame fails here)."""
    s = obj.neuvol
    if not s.source_path:
        raise NeuvolError(f"{obj.name}: no source volume to compress (import one first)")
    path = str(resolve(obj, "source_path"))
    ext = Path(path).suffix.lower()
    grid = s.source_grid or None
    if s.source_frames:
        pattern, listed = find_frames(path, parse_frames(s.source_frames))
        if ext != ".vdb":
            return _read_directly(path, s, frames=s.source_frames)
        staged = FramePattern(str(folder / Path(pattern.prefix).name), pattern.width,
                              pattern.suffix[: -len(ext)] + ".npz")
        return TrainingInput(staged.text(), frames=s.source_frames, grid_to_read=grid,
                             handover=[(p, staged.path(n)) for n, p in listed])
    if not os.path.isfile(path):
        raise NeuvolError(f"{path}: source volume not found")
    if ext != ".vdb":
        return _read_directly(path, s)
    npz = folder / (Path(path).stem + ".npz")
    return TrainingInput(str(npz), grid_to_read=grid, handover=[(Path(path), npz)])


def _read_directly(path: str, s, frames: str = "") -> TrainingInput:
    raw = Path(path).suffix.lower() == ".raw"
    return TrainingInput(path, frames=frames, shape=tuple(s.source_dims) if raw else None,
                         dtype=s.source_dtype if raw else "")


def remove_stale(blends: Path, older_than_s: float = 86400.0) -> None:
    """Hand-over folders a crashed Blender left in the per-.blend caches (`package.cache_dir`;
    a running job's folder is younger)."""
    for folder in blends.glob("*/training/*"):
        try:
            if folder.is_dir() and time.time() - folder.stat().st_mtime > older_than_s:
                shutil.rmtree(folder, ignore_errors=True)
        except OSError:
            pass


def register() -> None:
    remove_stale(user_dir("blends"))
