"""World-space training of an fV-SRN network on one volume (paper sec. 5).

Each epoch draws fresh positions (uniform, density-weighted or adaptive) with the trilinearly
interpolated reference as target, and steps Adam with a cosine-decayed learning rate. The
schedule follows the larger of epoch progress and time progress (updated every step), so a
time-limited run still anneals and ends on time. The best epoch's weights are kept, so stopping early (time limit or cancel) never loses
a better model.
"""
from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from .config import NetworkConfig
from .errors import NeuvolError
from .model import FVSRN, trilinear_corners
from .sampling import CellSampler, coarse_cells, density_weights

LOSSES = ("l1", "l2")
SAMPLINGS = ("uniform", "density", "adaptive")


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

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise NeuvolError(f"unknown loss {self.loss!r}; choose l1 or l2")
        if self.sampling not in SAMPLINGS:
            raise NeuvolError(f"unknown sampling {self.sampling!r}; choose {', '.join(SAMPLINGS)}")
        if self.epochs < 1:
            raise NeuvolError(f"epochs must be at least 1, got {self.epochs}")
        if self.time_limit is not None and self.time_limit <= 0:
            raise NeuvolError(f"time limit must be positive, got {self.time_limit}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise NeuvolError(f"unknown device {self.device!r}; choose auto, cpu or cuda")


@dataclass
class Progress:
    """What the CLI progress bar and the Blender panel show."""

    epoch: int
    epochs: int
    loss: float
    psnr_db: float
    elapsed_s: float
    eta_s: float
    fraction: float


@dataclass
class TrainResult:
    model: FVSRN
    epochs: int
    seconds: float
    best_loss: float
    psnr_estimate_db: float
    samples_per_second: float
    stopped: str  # "epochs", "time limit" or "cancelled"
    history: list[float] = field(default_factory=list)


def resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise NeuvolError("--device cuda: no CUDA GPU is available to PyTorch")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def reference_at(volume: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of a (Z, Y, X) volume at u with the voxel-centre convention."""
    z, y, x = volume.shape
    idx, w = trilinear_corners(u, (x, y, z))
    return (volume.reshape(-1)[idx] * w).sum(1)


def _lr_at(s: TrainSettings, fraction: float) -> float:
    cos = 0.5 * (1 + math.cos(math.pi * min(1.0, fraction)))
    return s.lr * (s.final_lr_fraction + (1 - s.final_lr_fraction) * cos)


def train(
    normalised: np.ndarray,
    cfg: NetworkConfig,
    settings: TrainSettings,
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Fit a network to a normalised (Z, Y, X) float32 volume in [0, 1]."""
    s = settings
    torch.manual_seed(s.seed)
    torch.set_num_threads(s.threads or len(os.sched_getaffinity(0)))
    device = resolve_device(s.device)
    gen = torch.Generator().manual_seed(s.seed)
    vol = torch.from_numpy(np.ascontiguousarray(normalised, dtype=np.float32))
    vol_dev = vol.to(device)
    z, y, x = vol.shape
    model = FVSRN(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=s.lr)
    # Epochs are kept short so progress, the best-model check and cancelling stay responsive.
    per_epoch = s.samples_per_epoch or int(np.clip(x * y * z, 2**18, 2**20))
    batch = min(s.batch_size, per_epoch)
    steps = max(1, per_epoch // batch)
    cells = coarse_cells((x, y, z))
    sampler = CellSampler(cells, gen)
    if s.sampling == "density":
        sampler.set_weights(density_weights(vol, cells))

    best_state, best_loss, best_mse = None, math.inf, math.inf
    history: list[float] = []
    t0 = time.perf_counter()
    stopped, epoch, samples = "epochs", 0, 0

    def fraction_done(epoch_progress: float) -> float:
        by_time = (time.perf_counter() - t0) / s.time_limit if s.time_limit else 0.0
        return min(1.0, max(epoch_progress / s.epochs, by_time))

    for epoch in range(1, s.epochs + 1):
        if s.sampling == "adaptive" and epoch > 1 and (epoch - 1) % s.resample_every == 0:
            sampler.set_weights(_error_grid(model, vol_dev, cells, gen, device))
        total, total_mse, done = 0.0, 0.0, 0
        model.train()
        for step in range(steps):
            lr = _lr_at(s, fraction_done(epoch - 1 + step / steps))
            for g in opt.param_groups:
                g["lr"] = lr
            u = sampler.draw(batch).to(device)
            target = reference_at(vol_dev, u)
            diff = model(u) - target
            loss = diff.abs().mean() if s.loss == "l1" else (diff * diff).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
            total_mse += float((diff.detach() ** 2).mean())
            done += 1
            if s.time_limit is not None and time.perf_counter() - t0 >= s.time_limit:
                stopped = "time limit"
                break
            if should_stop is not None and should_stop():
                stopped = "cancelled"
                break
        samples += done * batch
        ep_loss, ep_mse = total / done, total_mse / done
        history.append(ep_loss)
        if ep_loss < best_loss:
            best_loss, best_mse = ep_loss, ep_mse
            best_state = copy.deepcopy(model.state_dict())
        elapsed = time.perf_counter() - t0
        frac = fraction_done(epoch)
        if progress is not None:
            eta = elapsed / max(frac, 1e-9) * (1 - frac)
            progress(Progress(epoch, s.epochs, ep_loss, _psnr(ep_mse), elapsed, eta, frac))
        if stopped != "epochs":
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    seconds = time.perf_counter() - t0
    model.eval()
    return TrainResult(model.cpu(), epoch, seconds, best_loss, _psnr(best_mse),
                       samples / max(seconds, 1e-9), stopped, history)


def _psnr(mse: float) -> float:
    return float(-10.0 * math.log10(max(mse, 1e-20)))


@torch.no_grad()
def _error_grid(model: FVSRN, vol: torch.Tensor, cells, gen, device) -> torch.Tensor:
    """Mean |error| per coarse cell from 8 random positions per cell (paper sec. 5.4)."""
    cz, cy, cx = cells
    n = cz * cy * cx
    idx = torch.arange(n).repeat_interleave(8)
    iz, iy, ix = idx // (cy * cx), (idx // cx) % cy, idx % cx
    base = torch.stack([ix, iy, iz], 1).float()
    u = ((base + torch.rand(base.shape, generator=gen)) / torch.tensor([cx, cy, cz])).to(device)
    err = torch.empty(u.shape[0], device=device)
    for i in range(0, u.shape[0], 1 << 18):
        uu = u[i:i + (1 << 18)]
        err[i:i + (1 << 18)] = (model(uu) - reference_at(vol, uu)).abs()
    return err.cpu().reshape(n, 8).mean(1).reshape(cz, cy, cx)
