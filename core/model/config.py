"""The configuration object that fully describes an fV-SRN network (docs/model.md).

The asset stores it verbatim (as JSON), and the trainer, the numpy evaluator and the CUDA kernel
generator all read their shapes from it, so a network can never be evaluated with a different
layout than it was trained with.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from ..errors import NeuvolError

ACTIVATIONS = ("snakealt", "snake", "sine", "relu")
OUTPUT_MODES = ("density",)
TIME_ENCODINGS = ("none", "latent", "direct")


@dataclass(frozen=True)
class NetworkConfig:
    """One fV-SRN network.

    channels: hidden width c (multiple of 16 for the TensorCore kernel).
    hidden_layers: layers of width c with activation; a linear output layer follows.
    latent_features: F, channels of the latent grid (multiple of 16; 0 disables the grid).
    latent_res: (Rx, Ry, Rz) texels of the latent grid.
    activation: one of ACTIVATIONS.
    output_mode: what the network predicts; only "density" so far (room for gradients, RGBA).
    time_encoding: "none" for a single volume; "latent" (keyframe grids only) or "direct"
        (keyframe grids plus time as the input slot t) for sequences.
    """

    channels: int = 32
    hidden_layers: int = 3
    latent_features: int = 16
    latent_res: tuple[int, int, int] = (32, 32, 32)
    activation: str = "snakealt"
    output_mode: str = "density"
    time_encoding: str = "none"

    def __post_init__(self) -> None:
        object.__setattr__(self, "latent_res", tuple(int(r) for r in self.latent_res))
        if self.channels < 16 or self.channels % 16:
            raise NeuvolError(f"network channels must be a positive multiple of 16, got {self.channels}")
        if self.latent_features < 0 or self.latent_features % 16:
            raise NeuvolError(f"latent features must be a multiple of 16, got {self.latent_features}")
        if self.hidden_layers < 1:
            raise NeuvolError(f"hidden layers must be at least 1, got {self.hidden_layers}")
        if len(self.latent_res) != 3 or min(self.latent_res) < 2:
            raise NeuvolError(f"latent grid resolution must be 3 values >= 2, got {self.latent_res}")
        if self.activation not in ACTIVATIONS:
            raise NeuvolError(f"unknown activation {self.activation!r}; choose one of {', '.join(ACTIVATIONS)}")
        if self.output_mode not in OUTPUT_MODES:
            raise NeuvolError(f"unknown output mode {self.output_mode!r}")
        if self.time_encoding not in TIME_ENCODINGS:
            raise NeuvolError(f"unknown time encoding {self.time_encoding!r}")

    @property
    def fourier_features(self) -> int:
        """m = (c - 4) / 2: position (3) + time (1) + sin/cos (2m) fill exactly c inputs."""
        return (self.channels - 4) // 2

    @property
    def input_width(self) -> int:
        """Width of the first layer's input: c encoded inputs plus F latent features."""
        return self.channels + self.latent_features

    @property
    def outputs(self) -> int:
        return 1

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of every linear layer, output layer last."""
        c = self.channels
        shapes = [(c, self.input_width)] + [(c, c)] * (self.hidden_layers - 1)
        return shapes + [(self.outputs, c)]

    def parameter_count(self) -> int:
        return sum(o * i + o for o, i in self.layer_shapes())

    def to_dict(self) -> dict:
        d = asdict(self)
        d["latent_res"] = list(self.latent_res)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise NeuvolError(f"network config has unknown fields: {', '.join(sorted(unknown))}")
        return cls(**d)
