"""Training snapshots: the network as it is learning, saved beside the output every few seconds,
so a viewer (Blender's viewport overlay) shows the volume sharpen while it trains.

A snapshot is an ordinary asset (`NAME.training.nvol` beside `NAME.nvol`) without a brick grid
(computing one decodes the whole volume) and with `header["snapshot"]` saying which epoch it is;
it is written atomically, so a reader sees a whole file or the previous one, and removed once
the final asset is saved or training fails.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from ..asset.format import save_asset

SUFFIX = ".training.nvol"


def snapshot_path(output: str | os.PathLike) -> Path:
    """Where the training of `output` leaves its snapshots: `smoke.nvol` -> `smoke.training.nvol`."""
    out = Path(output)
    return out.with_name(out.stem + SUFFIX)


class SnapshotWriter:
    """Saves a snapshot at most every `every_s` seconds (the first one after `every_s` too: the
    first epochs are noise)."""

    def __init__(self, path: str | os.PathLike, every_s: float):
        self.path = Path(path)
        self.every_s = float(every_s)
        self._last = time.monotonic()
        self.written = 0

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.every_s

    def write(self, asset, epoch: int) -> None:
        asset.header["snapshot"] = {"epoch": int(epoch)}
        save_asset(asset, self.path)
        self._last = time.monotonic()
        self.written += 1

    def remove(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
