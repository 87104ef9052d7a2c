"""What `compress()` is asked to do, as plain data (no torch, no numba): the size target, the
network, training and sequence settings. The command line builds it from its arguments
(core/cli/arguments.py), scripts and the Blender add-on build it directly."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..model.config import NetworkConfig


@dataclass
class CompressSettings:
    """A size target (ratio or max_bytes; ratio wins if both) plus the network and training setup.

    network: the base network; its latent_res is replaced by the budget's choice when a size
    target is given. epochs: None trains 200 epochs, or until time_limit when one is given.
    Training fields are passed through to core/train/settings.TrainSettings.
    """

    ratio: float | None = None
    max_bytes: int | None = None
    network: NetworkConfig = field(default_factory=NetworkConfig)
    epochs: int | None = None
    time_limit: float | None = None
    lr: float = 0.01
    loss: str = "l1"
    batch_size: int = 16384
    sampling: str = "uniform"
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    keyframe_every: int = 10  # sequences: a latent grid every K-th frame (and at the last frame)
    train_every: int = 1  # sequences: train on every N-th frame (and every keyframe)
    memory_limit: int | None = None  # bytes; None: half the physical RAM (core/util/memory.py)
    full_evaluation: bool = False  # sequences: every voxel of every frame instead of a subsample
    # Latent grid coding: "auto" (with a size target, the rate–distortion search of
    # core/pipeline/rd_search.py picks the coded bits per latent value; else its default; a sequence's
    # grids are plain), a number of
    # mean coded bits per value to train for (quantisation-aware, core/train/latent_rate.py), or
    # "plain": min/max 8-bit grids trained without a rate term (asset format 1's way).
    latent_bits: float | str = "auto"
    latent_step: float = 0.0625
    # Under "auto" the search may also change the network's latent features (16 or 32); False
    # keeps the configured count (the CLI's --latent-features given explicitly).
    search_features: bool = True
