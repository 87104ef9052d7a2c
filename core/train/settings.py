"""How to train, as plain data that needs no torch: `TrainSettings`, the rate term's
`RateSettings`, and the choices the command line and the Blender add-on offer for them (where
training runs, its loss, where its samples come from). core/train/trainer.py does the training."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import NeuvolError
from ..util.choices import Choice, values

DEVICES = (
    Choice("auto", "Auto", "CUDA when the training Python's PyTorch has a GPU, else the CPU"),
    Choice("cpu", "CPU", "Train on the CPU (the fused numba step)"),
    Choice("cuda", "CUDA", "Train on an NVIDIA GPU through PyTorch; an error when there is none"),
)
LOSSES = (
    Choice("l1", "L1", "Mean absolute error (the paper's choice)"),
    Choice("l2", "L2", "Mean squared error"),
)
SAMPLINGS = (
    Choice("uniform", "Uniform", "Positions uniform in the volume's box"),
    Choice("density", "Density", "Positions weighted towards dense voxels"),
    Choice("adaptive", "Adaptive", "Positions weighted by the network's current error"),
)


@dataclass(frozen=True)
class RateSettings:
    """Quantisation-aware latents with a rate term (core/train/latent_rate.py).

    step: Δ, the quantisation step of every latent value (the network's first layer sets the
    scale the values live at, so one fixed step for all channels loses nothing).
    bits_per_value: the mean coded bits per latent value to steer to (from the size budget).
    hard_from: the fraction of the schedule after which the forward pass sees rounded values."""

    step: float = 0.0625
    bits_per_value: float = 2.0
    hard_from: float = 0.85


@dataclass
class TrainSettings:
    """How to train. `epochs` is an upper bound when `time_limit` is set."""

    epochs: int = 200
    time_limit: float | None = None
    lr: float = 0.01
    final_lr_fraction: float = 0.02
    loss: str = "l1"
    batch_size: int = 16384
    samples_per_epoch: int | None = None  # default: the voxel count, clamped to [2^18, 2^20]
    sampling: str = "uniform"
    resample_every: int = 10  # epochs between adaptive error-grid updates
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    resident_frames: int | None = None  # sequences: frames held at once (None: all); core/train/working_set.py
    rate: RateSettings | None = None  # quantisation-aware latents with a rate term

    def __post_init__(self) -> None:
        for what, value, choices in (("loss", self.loss, LOSSES), ("sampling", self.sampling, SAMPLINGS),
                                     ("device", self.device, DEVICES)):
            if value not in values(choices):
                raise NeuvolError(f"unknown {what} {value!r}; choose {', '.join(values(choices))}")
        if self.epochs < 1:
            raise NeuvolError(f"epochs must be at least 1, got {self.epochs}")
        if self.time_limit is not None and self.time_limit <= 0:
            raise NeuvolError(f"time limit must be positive, got {self.time_limit}")
