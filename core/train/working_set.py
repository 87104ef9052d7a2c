"""What the trainer learns from, held in bounded memory: a rotating working set of frames.

A smoke cache of 200 frames at 256^3 is 13 GB as float32, a 1024^3 scan 4 GB; neither may be
held whole, nor as float32 where the source is 8 or 16 bit. So frames stay in their source
dtype (normalised only where the trainer gathers a sample's eight corners) and, when not all
of them fit, only `slots` frames are resident.

Schedule (documented in docs/training.md): the training frames are put in one seeded random
order; the first `slots` are loaded; after every epoch the `swap` longest-resident frames
(a quarter of the set) are replaced by the next frames of that order, read by a background
thread during the epoch. So every training frame is resident for `slots / swap` = 4
consecutive epochs out of every `frames / swap`, and each sample draws uniformly among the
resident frames. With every frame resident nothing rotates and training is what it always was.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

# Source dtypes the trainer keeps as they are (torch gathers and converts them); others become float32.
_KEPT = {np.dtype(np.uint8): torch.uint8, np.dtype(np.int8): torch.int8, np.dtype(np.int16): torch.int16,
         np.dtype(np.float16): torch.float16, np.dtype(np.float32): torch.float32}


def storage_dtype(dtype: np.dtype) -> np.dtype:
    """The dtype a frame of this source dtype is held in while training."""
    dtype = np.dtype(dtype)
    return dtype if dtype in _KEPT else np.dtype(np.float32)


@dataclass
class TrainingFrames:
    """`count` frames of one (X, Y, Z) box, frame j given by `load(j)` as a (Z, Y, X) array in
    any numeric dtype; its values normalise as (v - lo) / (hi - lo). Where the frames sit in
    time is the trainer's FrameTimes."""

    count: int
    dims: tuple[int, int, int]
    load: Callable[[int], np.ndarray]
    value_range: tuple[float, float]
    dtype: np.dtype

    @staticmethod
    def from_array(data: np.ndarray, value_range: tuple[float, float] = (0.0, 1.0)) -> "TrainingFrames":
        """A (Z, Y, X) volume or a (T, Z, Y, X) stack already in memory."""
        stack = data[None] if data.ndim == 3 else data
        z, y, x = stack.shape[1:]
        return TrainingFrames(stack.shape[0], (x, y, z), lambda j: stack[j], value_range, stack.dtype)

    @property
    def frame_bytes(self) -> int:
        x, y, z = self.dims
        return x * y * z * storage_dtype(self.dtype).itemsize


def _as_tensor(a: np.ndarray) -> torch.Tensor:
    """A frame as a tensor in its storage dtype, without a copy where it already is one."""
    a = np.ascontiguousarray(a, dtype=storage_dtype(a.dtype))
    if not a.flags.writeable:  # torch wants writable memory; a copy only for read-only maps
        a = a.copy()
    return torch.from_numpy(a)


class WorkingSet:
    """The resident frames as one (slots, Z, Y, X) tensor, rotated by `rotate()` between epochs."""

    def __init__(self, frames: TrainingFrames, slots: int, seed: int, device: torch.device):
        self.frames, self.device = frames, device
        self.slots = max(1, min(slots, frames.count))
        rotating = self.slots < frames.count
        self.order = (np.random.default_rng(seed).permutation(frames.count) if rotating
                      else np.arange(frames.count))
        self.swap = max(1, self.slots // 4)
        x, y, z = frames.dims
        if frames.count == 1:  # a single volume: train on it in place (a mapped file stays mapped)
            self.data = _as_tensor(frames.load(0)).reshape(1, z, y, x).to(device)
        else:
            self.data = torch.empty((self.slots, z, y, x), dtype=_KEPT[storage_dtype(frames.dtype)], device=device)
            for s in range(self.slots):
                self.data[s] = _as_tensor(frames.load(int(self.order[s])))
        self.resident = torch.as_tensor(self.order[:self.slots].copy(), dtype=torch.long)
        self._next, self._evict = self.slots, 0
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="neuvol-frames") if rotating else None
        self._pending = None
        self._prefetch()

    @property
    def rotating(self) -> bool:
        return self._pool is not None

    def _upcoming(self) -> list[int]:
        n = self.frames.count
        return [int(self.order[(self._next + k) % n]) for k in range(self.swap)]

    def _prefetch(self) -> None:
        if self._pool is not None:
            upcoming = self._upcoming()
            self._pending = self._pool.submit(lambda: [(j, _as_tensor(self.frames.load(j))) for j in upcoming])

    def rotate(self) -> bool:
        """Swap the longest-resident frames for the prefetched ones; False when all are resident."""
        if self._pool is None:
            return False
        for j, frame in self._pending.result():
            self.data[self._evict] = frame
            self.resident[self._evict] = j
            self._evict = (self._evict + 1) % self.slots
        self._next += self.swap
        self._prefetch()
        return True

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def memory_for(frames: TrainingFrames, slots: int) -> int:
    """Bytes the working set holds with `slots` resident frames (plus the prefetched ones)."""
    if frames.count == 1:
        return frames.frame_bytes
    slots = min(slots, frames.count)
    return (slots + (max(1, slots // 4) if slots < frames.count else 0)) * frames.frame_bytes
