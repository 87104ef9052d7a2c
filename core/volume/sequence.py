"""Reading time-varying volumes: a frame pattern (`smoke_####.vdb`, `smoke_%04d.vdb`), a
directory of frames, or an explicit frame list, into one array in one common box.

A smoke cache's frames each carry only their active bounding box, and that box grows as the
plume rises; a sequence asset needs one box for all frames. Frames are placed on their common
voxel lattice (the union of their boxes, in world space), so every voxel keeps its world
position; frames whose transforms are not the same lattice are refused rather than resampled.
Frame numbers are the numbers in the file names: time in an asset is measured in them.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from functools import reduce
from pathlib import Path
from typing import Callable
from typing import Sequence as Seq

import numpy as np

from ..errors import NeuvolError
from .files import EXTENSIONS, read_volume
from .volume import DEFAULT_GRID, Volume, normalised_to_world

_HASHES = re.compile(r"#+")
_PRINTF = re.compile(r"%(0?)(\d*)d")
_RANGE = re.compile(r"^\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*(?::\s*(\d+)\s*)?)?$")


@dataclass(frozen=True)
class FramePattern:
    """A file name with one frame-number slot: prefix + number (zero-padded to `width`) + suffix."""

    prefix: str
    width: int
    suffix: str

    def path(self, frame: int) -> Path:
        return Path(f"{self.prefix}{frame:0{self.width}d}{self.suffix}")

    def text(self) -> str:
        return f"{self.prefix}{'#' * max(self.width, 1)}{self.suffix}"

    def matches(self) -> dict[int, Path]:
        """Existing files of this pattern by frame number; a number must be written at exactly the
        pattern's padding (so `0001` and `001` cannot both be frame 1)."""
        folder = Path(self.prefix).parent
        head = Path(self.prefix).name
        if not folder.is_dir():
            raise NeuvolError(f"{self.text()}: directory {folder} does not exist")
        rx = re.compile(re.escape(head) + r"(-?\d+)" + re.escape(self.suffix) + "$")
        found: dict[int, Path] = {}
        for entry in os.listdir(folder):
            m = rx.match(entry)
            if m and f"{int(m[1]):0{self.width}d}" == m[1]:
                found[int(m[1])] = folder / entry
        return found


def is_sequence(source: str | os.PathLike) -> bool:
    """True for a frame pattern or a directory (what `read_sequence` accepts and a file is not)."""
    text = str(source)
    return bool(_HASHES.search(Path(text).name) or _PRINTF.search(Path(text).name)) or Path(text).is_dir()


def parse_pattern(source: str | os.PathLike) -> FramePattern:
    """`####` (width = number of #) or printf `%04d`/`%d` in the file name, exactly one slot."""
    text = str(source)
    name = Path(text).name
    folder = text[: len(text) - len(name)]
    slots = [(m.start(), m.end(), len(m[0])) for m in _HASHES.finditer(name)]
    slots += [(m.start(), m.end(), int(m[2] or 0)) for m in _PRINTF.finditer(name)]
    if len(slots) != 1:
        what = "no" if not slots else "more than one"
        raise NeuvolError(f"{text}: {what} frame-number slot in the file name (use #### or %04d once)")
    a, b, width = slots[0]
    return FramePattern(folder + name[:a], width, name[b:])


def parse_frames(text: str) -> list[int]:
    """Frame numbers from `A`, `A-B`, `A-B:STEP` and comma-separated lists of those, in order."""
    frames: list[int] = []
    for part in str(text).split(","):
        m = _RANGE.match(part)
        if not m:
            raise NeuvolError(f"--frames {text!r}: {part.strip()!r} is not A, A-B or A-B:STEP")
        a = int(m[1])
        b = int(m[2]) if m[2] is not None else a
        step = int(m[3]) if m[3] is not None else 1
        if b < a or step < 1:
            raise NeuvolError(f"--frames {text!r}: {part.strip()!r} must count upwards with a positive step")
        frames.extend(range(a, b + 1, step))
    if len(set(frames)) != len(frames):
        raise NeuvolError(f"--frames {text!r}: a frame is listed twice")
    return sorted(frames)


def format_frames(frames: Seq[int]) -> str:
    """Frame numbers written back in `parse_frames`' syntax (`0-59`, `0-58:2`, `1-3,7`), so a
    frame list travels as one short `--frames` argument however it was chosen."""
    numbers = sorted(int(n) for n in frames)
    parts: list[str] = []
    i = 0
    while i < len(numbers):
        j = i + 1
        step = numbers[j] - numbers[i] if j < len(numbers) else 1
        while j < len(numbers) and numbers[j] - numbers[j - 1] == step:
            j += 1
        if j - i >= 3 or (j - i == 2 and step == 1):
            parts.append(f"{numbers[i]}-{numbers[j - 1]}" + (f":{step}" if step > 1 else ""))
        else:
            j = i + 1
            parts.append(str(numbers[i]))
        i = j
    return ",".join(parts)


def _directory_pattern(folder: Path) -> FramePattern:
    """The one pattern a directory's volume files follow: the digit run that differs between them."""
    files = sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in EXTENSIONS
                   and not p.name.startswith("."))
    if len(files) < 2:
        raise NeuvolError(f"{folder}: a directory of frames needs at least two volume files "
                          f"({', '.join(EXTENSIONS)}), found {len(files)}")
    return _common_pattern(folder, files, str(folder))


def _common_pattern(folder: Path, files: list[str], where: str) -> FramePattern:
    """The pattern several file names share: the one digit run that differs between them."""
    split = [re.split(r"(\d+)", f) for f in files]
    shapes = {tuple(p if i % 2 == 0 else "#" for i, p in enumerate(s)) for s in split}
    if len(shapes) != 1:
        raise NeuvolError(f"{where}: the volume files do not follow one naming pattern "
                          f"(e.g. {files[0]} and {files[-1]}); give a pattern like name_####.vdb")
    parts = split[0]
    varying = [i for i in range(1, len(parts), 2) if len({int(s[i]) for s in split}) > 1]
    if len(varying) != 1:
        raise NeuvolError(f"{where}: cannot tell which number in the file names is the frame; "
                          f"give a pattern like name_####.vdb")
    i = varying[0]
    # The shortest written number is the padding: 0001..0060 -> 4, 1..10 -> 1, 9999, 10000 -> 4.
    width = min(len(s[i]) for s in split)
    return FramePattern(str(folder / "".join(parts[:i])), width, "".join(parts[i + 1:]))


def files_pattern(paths: Seq[str | os.PathLike]) -> tuple[FramePattern, list[int]]:
    """The pattern and frame numbers of several chosen frame files (a file browser's selection)."""
    files = [Path(p) for p in paths]
    folders = {f.parent for f in files}
    if len(files) < 2 or len(folders) != 1:
        what = "at least two files" if len(files) < 2 else "files in one folder"
        raise NeuvolError(f"{files[0] if files else '(no files)'}: a sequence of chosen frames needs {what}")
    (folder,) = folders
    pattern = _common_pattern(folder, sorted(f.name for f in files), str(folder))
    names = {f.name for f in files}
    frames = sorted(n for n, path in pattern.matches().items() if path.name in names)
    if len(frames) != len(names):
        raise NeuvolError(f"{folder}: the chosen files are not all frames of {Path(pattern.text()).name} "
                          f"(their numbers are padded differently)")
    return pattern, frames


# Digit runs in a NAME_XxYxZ_DTYPE tail are sizes and types, never frame numbers.
_NOT_FRAME = re.compile(r"\d+x\d+x\d+|(?:u?int|float)\d+")


def sibling_pattern(path: str | os.PathLike) -> FramePattern | None:
    """The numbered sequence a file is one frame of (`smoke_0007_64x96x64.vdb` next to
    `smoke_0008_64x96x64.vdb`), as Blender's volume import detects `name_0001.vdb` siblings: the
    digit run of the name with the most sibling files at the same padding; None when no other
    frame exists. A run without leading zeros may also be unpadded (`f_9.vdb` .. `f_10.vdb`)."""
    p = Path(path)
    if not p.parent.is_dir():
        return None
    spans = [m.span() for m in _NOT_FRAME.finditer(p.name)]
    best: tuple[int, FramePattern] | None = None
    for m in re.finditer(r"\d+", p.name):
        if any(a <= m.start() < b for a, b in spans):
            continue
        widths = {len(m[0])} | ({1} if not m[0].startswith("0") else set())
        for width in sorted(widths, reverse=True):
            pattern = FramePattern(str(p.parent / p.name[:m.start()]), width, p.name[m.end():])
            count = len(pattern.matches())
            if count >= 2 and (best is None or count >= best[0]):
                best = (count, pattern)
    return best[1] if best is not None else None


def find_frames(source: str | os.PathLike, frames: Seq[int] | None = None) -> tuple[FramePattern, list[tuple[int, Path]]]:
    """The pattern and the (frame, path) list of a sequence, each listed frame present.

    Without an explicit frame list every matching file is a frame; their numbers must then be
    evenly spaced (0, 2, 4, ... is a sequence saved every 2nd step; 0, 1, 3 has frame 2 missing).
    """
    p = Path(source)
    pattern = _directory_pattern(p) if p.is_dir() else parse_pattern(source)
    if frames is not None:
        if not frames:
            raise NeuvolError(f"{pattern.text()}: the frame list is empty")
        out = []
        for n in frames:
            path = pattern.path(n)
            if not path.is_file():
                raise NeuvolError(f"{path}: frame {n} is missing")
            out.append((n, path))
        return pattern, out
    found = pattern.matches()
    if not found:
        raise NeuvolError(f"{pattern.text()}: no frame files match")
    numbers = sorted(found)
    if len(numbers) > 1:
        step = reduce(math.gcd, (b - a for a, b in zip(numbers, numbers[1:])))
        for n in range(numbers[0], numbers[-1] + 1, step):
            if n not in found:
                raise NeuvolError(f"{pattern.path(n)}: frame {n} is missing (the sequence has frames "
                                  f"{numbers[0]}-{numbers[-1]} every {step})")
    return pattern, [(n, found[n]) for n in numbers]


@dataclass
class VolumeSequence:
    """Frames of one time-varying volume, all in one box.

    data: (T, Z, Y, X) in the source dtype, one frame per entry of `frames`.
    frames: source frame numbers (increasing): the time axis of an asset.
    index_to_world: 4x4 of the common box (voxel centres at integer indices), as in `Volume`.
    frame_bytes: voxel bytes of each frame as read (a VDB frame: its own active box), the
        numerator of the sequence's compression ratio.
    paths: the file of each frame.
    """

    data: np.ndarray
    frames: list[int]
    index_to_world: np.ndarray
    source: str
    grid_name: str = DEFAULT_GRID
    frame_bytes: list[int] = field(default_factory=list)
    paths: list[Path] = field(default_factory=list)

    @property
    def dims(self) -> tuple[int, int, int]:
        _, z, y, x = self.data.shape
        return (x, y, z)

    @property
    def nbytes(self) -> int:
        """All frames' source voxel bytes: what the ratio of a sequence asset is measured against."""
        return int(sum(self.frame_bytes))

    def value_range(self) -> tuple[float, float]:
        return float(self.data.min()), float(self.data.max())

    def frame(self, i: int) -> Volume:
        """Frame number i of the list (not the frame number) as a Volume in the common box."""
        return Volume(self.data[i], self.index_to_world, str(self.paths[i]) if self.paths else "", self.grid_name)

    def normalised_to_world(self) -> np.ndarray:
        return Volume(self.data[0], self.index_to_world).normalised_to_world()

    @property
    def dtype(self) -> np.dtype:
        return self.data.dtype

    def frame_data(self, i: int) -> np.ndarray:
        """Frame i of the list, (Z, Y, X) in the source dtype (what `StreamedSequence` reads on demand)."""
        return self.data[i]

    def sha256(self) -> str:
        return frames_digest(self.paths)


def frames_digest(paths: Seq[Path]) -> str:
    """Digest over the frames' file digests, in frame order."""
    outer = hashlib.sha256()
    for p in paths:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        outer.update(h.digest())
    return outer.hexdigest()


def read_sequence(
    source: str | os.PathLike,
    *,
    frames: Seq[int] | None = None,
    box: tuple[tuple[int, int, int], np.ndarray] | None = None,
    shape: Seq[int] | None = None,
    dtype: str | np.dtype | None = None,
    byteorder: str = "little",
    grid: str | None = None,
) -> VolumeSequence:
    """Read every frame (with `read_volume`'s checks) into the union of their boxes.

    box: ((X, Y, Z), index_to_world) to place the frames into instead of their union (e.g. an
    asset's box when evaluating against a subset of frames); a frame outside it is an error.
    Voxels outside a frame's own box are 0 (the background of a fog volume).
    """
    pattern, listed = find_frames(source, frames)
    name = str(source) if Path(source).is_dir() else pattern.text()
    vols = [_read_frame(n, path, shape, dtype, byteorder, grid) for n, path in listed]
    first = vols[0]
    for v in vols[1:]:
        _check_dtype(v, listed[0][0], first.data.dtype)
    if box is None:
        ref = np.asarray(first.index_to_world, dtype=np.float64)
    else:
        ref = np.asarray(box[1], dtype=np.float64)
    offsets = [_lattice_offset(ref, v, n, listed[0][0] if box is None else None) for (n, _), v in zip(listed, vols)]
    if box is None:
        dims, to_world, offsets = _union_box(ref, offsets, [v.dims for v in vols], name)
    else:
        dims = tuple(int(d) for d in box[0])
        to_world = ref.copy()
        for (n, path), o, v in zip(listed, offsets, vols):
            if min(v.dims) > 0 and (np.any(o < 0) or np.any(o + np.array(v.dims) > np.array(dims))):
                raise NeuvolError(f"{path}: frame {n} lies outside the asset's box "
                                  f"({'x'.join(map(str, dims))} voxels)")
    x, y, z = dims
    data = np.zeros((len(vols), z, y, x), dtype=first.data.dtype)
    for t, (o, v) in enumerate(zip(offsets, vols)):
        if min(v.dims) == 0:
            continue
        (ox, oy, oz), (vx, vy, vz) = o, v.dims
        data[t, oz:oz + vz, oy:oy + vy, ox:ox + vx] = v.data
    sources = [Path(v.source) for v in vols]
    if len(sources) > 1 and sources != [p for _, p in listed]:
        # Hand-over frames (.npz, written by Blender for a training process) name the files they
        # were read from: the asset records those, not the temporary copies.
        name = _common_pattern(sources[0].parent, [s.name for s in sources], name).text()
    return VolumeSequence(data, [n for n, _ in listed], to_world, name, first.grid_name,
                          [v.nbytes for v in vols], sources)


@dataclass(frozen=True)
class FrameRecord:
    """What a scan learns about one frame without keeping its voxels."""

    frame: int
    path: Path
    source: Path  # the file it was read from (a hand-over .npz names its original)
    dims: tuple[int, int, int]
    index_to_world: np.ndarray
    nbytes: int
    value_range: tuple[float, float]
    dtype: np.dtype
    grid_name: str


@dataclass
class SequenceBox:
    """Where a sequence's frames lie and what they weigh, without their voxels: what an importer
    needs to place a sequence (and report its size) before anything is trained, and what
    training streams frames from (`frame_data` reads one frame on demand).

    Same frames, dims, index_to_world, grid name and frame_bytes as `read_sequence` gives.
    """

    frames: list[int]
    dims: tuple[int, int, int]
    index_to_world: np.ndarray
    source: str
    grid_name: str
    dtype: np.dtype
    frame_bytes: list[int]
    records: list[FrameRecord] = field(default_factory=list)
    offsets: list[np.ndarray] = field(default_factory=list)
    read_options: dict = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return int(sum(self.frame_bytes))

    @property
    def paths(self) -> list[Path]:
        return [r.source for r in self.records]

    def value_range(self) -> tuple[float, float]:
        """(min, max) over every frame, from the scan."""
        return (min(r.value_range[0] for r in self.records), max(r.value_range[1] for r in self.records))

    def normalised_to_world(self) -> np.ndarray:
        return normalised_to_world(self.dims, self.index_to_world)

    def frame_data(self, i: int) -> np.ndarray:
        """Frame i of the list read again and placed in the box: (Z, Y, X) in the source dtype,
        0 outside the frame's own box."""
        r = self.records[i]
        v = _read_frame(r.frame, r.path, **self.read_options)
        x, y, z = self.dims
        if min(v.dims) == 0:
            return np.zeros((z, y, x), dtype=self.dtype)
        if v.dims == self.dims and not self.offsets[i].any():
            return np.ascontiguousarray(v.data)
        data = np.zeros((z, y, x), dtype=self.dtype)
        (ox, oy, oz), (vx, vy, vz) = self.offsets[i], v.dims
        data[oz:oz + vz, oy:oy + vy, ox:ox + vx] = v.data
        return data

    def sha256(self) -> str:
        return frames_digest(self.paths)


def scan_frames(
    listed: Seq[tuple[int, Path]],
    *,
    shape: Seq[int] | None = None,
    dtype: str | np.dtype | None = None,
    byteorder: str = "little",
    grid: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[FrameRecord]:
    """One record per (frame, path), reading one frame at a time: the part of a scan that
    distributed training splits between processes (each scans its share, records are gathered)."""
    records = []
    for n, path in listed:
        v = _read_frame(n, path, shape, dtype, byteorder, grid)
        lo, hi = v.value_range() if v.data.size else (0.0, 0.0)
        records.append(FrameRecord(n, path, Path(v.source), v.dims, np.asarray(v.index_to_world, dtype=np.float64),
                                   v.nbytes, (lo, hi), v.data.dtype, v.grid_name))
        del v
        if progress is not None:
            progress(len(records), len(listed))
    return records


def box_from_records(records: Seq[FrameRecord], name: str, read_options: dict | None = None) -> SequenceBox:
    """The union box of scanned frames (as `read_sequence` would place them)."""
    first = records[0]
    for r in records[1:]:
        if r.dtype != first.dtype:
            raise NeuvolError(f"{r.source}: voxel type {r.dtype} differs from frame {first.frame}'s {first.dtype}")
    ref = first.index_to_world
    offsets = [_record_offset(ref, r, first.frame) for r in records]
    box_dims, to_world, offsets = _union_box(ref, offsets, [r.dims for r in records], name)
    sources = [r.source for r in records]
    if len(sources) > 1 and sources != [r.path for r in records]:
        name = _common_pattern(sources[0].parent, [s.name for s in sources], name).text()
    return SequenceBox([r.frame for r in records], box_dims, to_world, name, first.grid_name, first.dtype,
                       [r.nbytes for r in records], list(records), offsets, dict(read_options or {}))


def _record_offset(ref: np.ndarray, r: FrameRecord, ref_frame: int) -> np.ndarray:
    return _lattice_offset(ref, Volume(np.zeros((0, 0, 0)), r.index_to_world, str(r.source)), r.frame, ref_frame)


def scan_sequence(
    source: str | os.PathLike,
    *,
    frames: Seq[int] | None = None,
    shape: Seq[int] | None = None,
    dtype: str | np.dtype | None = None,
    byteorder: str = "little",
    grid: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    group=None,
) -> SequenceBox:
    """The box `read_sequence` puts these frames in, reading one frame at a time, so that a long
    cache is never held in memory whole (Blender imports it before a training process reads it;
    compress streams frames from it). progress(frames read, frames) is called after each frame
    (and may raise to stop the scan). `group` (core/train/distributed.Group): each process scans its
    share of the frames and all get every record."""
    pattern, listed = find_frames(source, frames)
    name = str(source) if Path(source).is_dir() else pattern.text()
    options = {"shape": shape, "dtype": dtype, "byteorder": byteorder, "grid": grid}
    if group is None:
        records = scan_frames(listed, progress=progress, **options)
    else:
        mine = scan_frames(group.share(listed), progress=progress, **options)
        records = sorted((r for part in group.gather(mine) for r in part), key=lambda r: r.frame)
    return box_from_records(records, name, options)


def _read_frame(n: int, path: Path, shape=None, dtype=None, byteorder: str = "little", grid: str | None = None) -> Volume:
    """A frame; an empty VDB frame (a smoke cache before its emitter starts) is 0x0x0, which the
    union box skips and the sequence holds as zeros."""
    try:
        return read_volume(path, shape=shape, dtype=dtype, byteorder=byteorder, grid=grid, allow_empty=True)
    except NeuvolError as e:
        raise NeuvolError(f"frame {n}: {e}") from None


def _check_dtype(v: Volume, first_frame: int, first_dtype: np.dtype) -> None:
    if v.data.dtype != first_dtype:
        raise NeuvolError(f"{v.source}: voxel type {v.data.dtype} differs from frame {first_frame}'s {first_dtype}")


def _union_box(ref: np.ndarray, offsets: list[np.ndarray], dims: list[tuple[int, int, int]], name: str
               ) -> tuple[tuple[int, int, int], np.ndarray, list[np.ndarray]]:
    """(dims, index_to_world, each frame's offset in it) of the union of frame boxes on `ref`'s
    lattice; empty (0x0x0) frames take no part."""
    boxes = [(o, np.array(d)) for o, d in zip(offsets, dims) if min(d) > 0]
    if not boxes:
        raise NeuvolError(f"{name}: every frame is empty (no active voxels)")
    lo = np.min([o for o, _ in boxes], axis=0)
    hi = np.max([o + d for o, d in boxes], axis=0)
    to_world = ref.copy()
    to_world[:3, 3] = ref[:3, :3] @ lo + ref[:3, 3]
    return tuple(int(d) for d in hi - lo), to_world, [o - lo for o in offsets]


def _lattice_offset(ref: np.ndarray, v: Volume, n: int | None, ref_frame: int | None) -> np.ndarray:
    """Integer index offset of a frame's box origin on the reference lattice."""
    m = np.asarray(v.index_to_world, dtype=np.float64)
    against = f"frame {ref_frame}" if ref_frame is not None else "the asset"
    scale = np.abs(ref[:3, :3]).max()
    if not np.allclose(m[:3, :3], ref[:3, :3], rtol=1e-5, atol=1e-7 * scale):
        raise NeuvolError(f"{v.source}: {_which(n)} has a different voxel size or orientation than {against}")
    off = np.linalg.solve(ref[:3, :3], m[:3, 3] - ref[:3, 3])
    rounded = np.rint(off)
    if np.abs(off - rounded).max() > 1e-3:
        raise NeuvolError(f"{v.source}: {_which(n)} is shifted by a fraction of a voxel against {against} "
                          f"(offset {np.round(off, 3).tolist()} voxels); frames must share one voxel lattice")
    return rounded.astype(np.int64)


def _which(n: int | None) -> str:
    return "the volume" if n is None else f"frame {n}"


def place_in_box(volume: Volume, dims: tuple[int, int, int], index_to_world: np.ndarray) -> Volume:
    """One frame on a box's lattice (e.g. an asset's), 0 outside the frame's own box."""
    ref = np.asarray(index_to_world, dtype=np.float64)
    (ox, oy, oz) = o = _lattice_offset(ref, volume, None, None)
    (vx, vy, vz) = volume.dims
    if np.any(o < 0) or np.any(o + np.array(volume.dims) > np.array(dims)):
        raise NeuvolError(f"{volume.source}: the volume lies outside the asset's box ({'x'.join(map(str, dims))} voxels)")
    x, y, z = dims
    data = np.zeros((z, y, x), dtype=volume.data.dtype)
    data[oz:oz + vz, oy:oy + vy, ox:ox + vx] = volume.data
    return Volume(data, ref.copy(), volume.source, volume.grid_name)
