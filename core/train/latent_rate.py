"""Quantisation-aware training of the latent grid with a rate term (docs/training.md, "Rate").

The asset stores each latent value as an integer multiple of one step Δ, entropy-coded per
channel (core/asset/section_coding.py), so what a value costs is the code length of its integer. The
trainer therefore trains the grid the way it will be stored:

- the forward pass sees each value with uniform noise of one step added (the expected effect of
  rounding, with a useful gradient), and in the last part of the schedule the rounded value
  itself (straight-through: the gradient passes to the unrounded value);
- the loss adds λ · (estimated bits per value). The estimate is the code length under a
  per-channel Laplace model centred on zero with its maximum-likelihood scale b (the mean
  magnitude): log2(2b/Δ) + |y|/(b ln 2) bits, whose gradient is sign(y)/(b ln 2) — a
  per-channel L1 pull towards zero, so values in empty or smooth regions collapse onto the zero
  level and code to almost nothing. (A constant offset per channel is the first layer's bias's
  business, so centring on zero loses nothing.)
- λ is not a knob: a controller steers it so that the grid's *exact* coded size — the order-0
  entropy of the rounded values, measured every few steps — meets the bits the size budget
  leaves for the grid. The estimate only has to point the gradient the right way.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..asset.section_coding import entropy_bits
from ..cpu_kernels import rate
from .settings import RateSettings

# Every this many steps the exact entropy is measured and λ and the channel scales updated.
CONTROL_EVERY = 8
# log λ = integral + PROPORTIONAL · e, the integral moving by INTEGRAL · e per update, with e the
# relative rate error clipped to ±1. The values answer λ with a lag (Adam's moments, a step of
# lr per update): the integral alone overshot and oscillated; the proportional part damps it.
INTEGRAL = 0.03
PROPORTIONAL = 1.5
INITIAL_LAMBDA = 1e-3


LEVEL_WINDOW = 1024  # levels counted per channel: ±512 steps, far beyond what training reaches


class LatentRate:
    """The rate term's state for one latent table (K, texels, F) during training: λ, the
    channels' scales, this step's forward table and rate gradient."""

    def __init__(self, settings: RateSettings, latent: torch.nn.Parameter, seed: int, graph: bool = False):
        """graph: the step is autograd's (the forward table must carry the gradient to the
        values); else the fused CPU step, which reads the table and writes the values' gradient."""
        self.s, self.latent, self.graph = settings, latent, graph
        self.values = latent.numel()
        self.integral = self.log_lambda = math.log(INITIAL_LAMBDA)
        self.seed = np.uint64(seed * 1_000_003 + 17)
        self.steps = 0
        self.bits_per_value = float("nan")
        self.scale = self._scale()
        self.cpu = latent.device.type == "cpu"
        if self.cpu:
            self.fwd = torch.empty_like(latent.detach())

    def _scale(self) -> np.ndarray:
        """b per channel: the Laplace model's maximum-likelihood scale, mean |value|."""
        v = self.latent.detach().abs().reshape(-1, self.latent.shape[-1]).mean(0)
        return np.maximum(v.cpu().numpy(), 0.05 * self.s.step).astype(np.float32)

    @property
    def lam(self) -> float:
        return math.exp(self.log_lambda)

    def weights(self) -> np.ndarray:
        """d(λ · mean bits)/d|value| per channel."""
        return (self.lam / (self.scale * math.log(2.0) * self.values)).astype(np.float32)

    def _rows(self, t: torch.Tensor) -> np.ndarray:
        return t.detach().numpy().reshape(-1, self.latent.shape[-1])

    def _draw(self) -> np.uint64:
        return self.seed + np.uint64(self.steps << 32)

    def forward_table(self, fraction: float) -> torch.Tensor:
        """The latent table this step's forward pass uses (noisy, or rounded once `hard_from`
        is reached), the gradient passing straight to the values."""
        hard = fraction >= self.s.hard_from
        self.steps += 1
        step = np.float32(self.s.step)
        if self.cpu:
            tab = self._rows(self.latent)
            rate.forward_table(tab, self._rows(self.fwd), step, self._draw(), hard, 0, tab.shape[0])
            return self.latent + (self.fwd - self.latent.detach()) if self.graph else self.fwd
        y = self.latent.detach()
        self.noisy = y + (torch.rand_like(y) - 0.5) * float(step)
        shown = torch.round(y / float(step)) * float(step) if hard else self.noisy
        return self.latent + (shown - y)

    def add_gradient(self) -> None:
        """Add λ · d(estimated bits)/d(value), at this step's noisy values, to the latent
        table's gradient (after the step's own gradient is in)."""
        if self.cpu:
            tab = self._rows(self.latent)
            rate.add_rate_gradient(tab, self._rows(self.latent.grad), self.weights(), np.float32(self.s.step),
                                           self._draw(), 0, tab.shape[0])
            return
        self.latent.grad.add_(torch.sign(self.noisy) * torch.from_numpy(self.weights()).to(self.noisy.device))

    def level_counts(self) -> np.ndarray:
        """(K, F, LEVEL_WINDOW) counts of the rounded table's levels."""
        values = self.latent.detach().cpu().numpy()
        counts = np.zeros((values.shape[0], values.shape[2], LEVEL_WINDOW), np.int64)
        rate.level_counts(values.reshape(-1, values.shape[2]), values.shape[1], np.float32(self.s.step), counts)
        return counts

    def control(self) -> None:
        """Every CONTROL_EVERY steps: measure the exact coded bits, move λ towards the target
        and refit the channels' scales (from the same counts: mean |level| · Δ)."""
        if self.steps % CONTROL_EVERY:
            return
        counts = self.level_counts()
        self.bits_per_value = entropy_bits(counts) / self.values
        err = max(-1.0, min(1.0, (self.bits_per_value - self.s.bits_per_value) / self.s.bits_per_value))
        self.integral += INTEGRAL * err
        self.log_lambda = self.integral + PROPORTIONAL * err
        levels = np.abs(np.arange(LEVEL_WINDOW) - LEVEL_WINDOW // 2) * self.s.step
        per_channel = counts.sum(axis=0)
        b = (per_channel * levels).sum(axis=1) / np.maximum(per_channel.sum(axis=1), 1)
        self.scale = np.maximum(b, 0.05 * self.s.step).astype(np.float32)
