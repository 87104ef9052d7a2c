"""World-space training of an fV-SRN network on one volume (paper sec. 5) or on the frames of a
sequence (paper sec. 8).

Each epoch draws fresh positions (uniform, density-weighted or adaptive) with the trilinearly
interpolated reference as target; for a sequence every sample also draws one of the training
frames, whose latent grid is the time-interpolation of its two keyframes' grids, and steps Adam with a cosine-decayed learning rate. The
schedule follows the larger of epoch progress and time progress (updated every step), so a
time-limited run still anneals and ends on time. The best epoch's weights are kept, so stopping early (time limit or cancel) never loses
a better model.

On a CPU the step itself (forward, loss, backward) is one fused numba kernel per thread
(core/train/cpu_step.py, docs/training.md); on a GPU it is autograd of core/model/torch_fvsrn.py. Everything
around the step, here, is the same for both.
"""
from __future__ import annotations

import copy
import math
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ..errors import NeuvolError
from ..model.config import NetworkConfig
from ..model.torch_fvsrn import FVSRN, trilinear_corners
from ..util.threads import pool
from .cpu_step import FusedStep
from .events import Phase, Progress
from .latent_rate import LatentRate
from .sampling import CellSampler, coarse_cells, density_weights
from .settings import TrainSettings
from .working_set import TrainingFrames, WorkingSet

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
    rate: dict | None = None  # quantisation-aware training: final λ and coded bits per latent value


def resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise NeuvolError("--device cuda: no CUDA GPU is available to PyTorch")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def reference_at(volume: torch.Tensor, u: torch.Tensor, frame: torch.Tensor | None = None,
                 value_range: tuple[float, float] = (0.0, 1.0)) -> torch.Tensor:
    """Trilinear interpolation of a (Z, Y, X) volume at u with the voxel-centre convention; of
    frame `frame[n]` of a (T, Z, Y, X) stack for sample n when frames are given. The volume may
    be in its source dtype: the interpolated value is normalised by `value_range`."""
    z, y, x = volume.shape[-3:]
    idx, w = trilinear_corners(u, (x, y, z))
    if frame is not None:
        idx = idx + (frame * (x * y * z))[:, None]
    r = (volume.reshape(-1)[idx].float() * w).sum(1)
    lo, hi = value_range
    return r if (lo, hi) == (0.0, 1.0) else (r - lo) * (1.0 / (hi - lo))


@dataclass(frozen=True)
class FrameTimes:
    """Where the frames of a training stack sit in time, for sequence training.

    times: time of each frame of the (T, Z, Y, X) stack, in source frame numbers.
    keyframes: increasing times of the latent grids (the asset's `keyframes`); every frame time
        must lie within [keyframes[0], keyframes[-1]].
    """

    times: tuple[float, ...]
    keyframes: tuple[float, ...]

    def keys(self, time_encoding: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per frame: (keyframe a, weight of keyframe a + 1, time input), as the evaluator
        computes them at decode time (core/evaluation/evaluator.py), so training and decoding agree."""
        k = np.asarray(self.keyframes, dtype=np.float64)
        t = np.asarray(self.times, dtype=np.float64)
        if len(k) == 1:
            zeros = torch.zeros(len(t))
            return torch.zeros(len(t), dtype=torch.long), zeros, zeros
        b = np.clip(np.searchsorted(k, t, side="right"), 1, len(k) - 1)
        a = b - 1
        w = (t - k[a]) / (k[b] - k[a])
        tn = (t - k[0]) / (k[-1] - k[0]) if time_encoding == "direct" else np.zeros_like(t)
        return (torch.from_numpy(a.astype(np.int64)), torch.from_numpy(w.astype(np.float32)),
                torch.from_numpy(tn.astype(np.float32)))


def _lr_at(s: TrainSettings, fraction: float) -> float:
    cos = 0.5 * (1 + math.cos(math.pi * min(1.0, fraction)))
    return s.lr * (s.final_lr_fraction + (1 - s.final_lr_fraction) * cos)


def train(
    data: np.ndarray | TrainingFrames,
    cfg: NetworkConfig,
    settings: TrainSettings,
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    times: FrameTimes | None = None,
    on_epoch: Callable[[torch.nn.Module, int], None] | None = None,
    group=None,
    clock: Callable[[], float] = time.perf_counter,
    on_phase: Callable[[Phase], None] | None = None,
) -> TrainResult:
    """Fit a network to a normalised (Z, Y, X) float32 volume in [0, 1], or, with `times`, to a
    (T, Z, Y, X) stack of frames with one latent grid per keyframe; or to `TrainingFrames`
    (frames in their source dtype, loaded on demand, `settings.resident_frames` at a time).
    `on_epoch(model, epoch)` sees the model as it is after each epoch (training snapshots).
    `group` (core/train/distributed.Group): this process trains one share of a data-parallel run.
    `clock`: seconds for the time limit (tests pass a fake one). `on_phase` hears "load" while a
    sequence's working set is read and "train" when training begins."""
    s = settings
    torch.manual_seed(s.seed)
    cores = len(os.sched_getaffinity(0))
    if group is not None:  # the processes on this machine share its cores
        cores = max(1, cores // int(os.environ.get("LOCAL_WORLD_SIZE", group.size)))
    torch.set_num_threads(s.threads or cores)
    device = resolve_device(s.device)
    # Each rank draws its own positions; rank 0's stream is a lone process's.
    gen = torch.Generator().manual_seed(s.seed + 7919 * (group.rank if group is not None else 0))
    if not isinstance(data, TrainingFrames):
        if np.ndim(data) != (3 if times is None else 4):
            raise ValueError("a (T, Z, Y, X) stack needs FrameTimes with T times; a (Z, Y, X) volume none")
        data = TrainingFrames.from_array(np.asarray(data, dtype=np.float32))
    if (times is None and data.count != 1) or (times is not None and len(times.times) != data.count):
        raise ValueError("T frames need FrameTimes with T times; a single volume none")
    x, y, z = data.dims
    frames = data.count if times is not None else 1
    resident = min(s.resident_frames or data.count, data.count)
    if on_phase is not None and data.count > 1:
        on_phase(Phase("load", f"{resident} of {data.count} training frames resident"))
    working = WorkingSet(data, resident, s.seed, device)
    if on_phase is not None:
        on_phase(Phase("train"))
    threads = torch.get_num_threads()
    try:
        return _fit(working, data.value_range, cfg, s, device, gen, (x, y, z), frames, times,
                    progress, should_stop, on_epoch, group, clock)
    finally:
        working.close()
        torch.set_num_threads(threads)


def _fit(working: WorkingSet, value_range, cfg: NetworkConfig, s: TrainSettings, device, gen, dims, frames: int,
         times: FrameTimes | None, progress, should_stop, on_epoch, group, clock) -> TrainResult:
    x, y, z = dims
    vol_dev = working.data if times is not None else working.data[0]
    model = FVSRN(cfg, len(times.keyframes) if times is not None else 1).to(device)
    ranks = 1
    if group is not None:
        group.broadcast_parameters(model)
        ranks = group.size
        if times is not None:  # each rank holds its share: epochs are sized by all frames
            frames = int(group.sum_(torch.tensor([frames]))[0])
    params = list(model.parameters())
    # Epochs are kept short so progress, the best-model check and cancelling stay responsive.
    per_epoch = s.samples_per_epoch or int(np.clip(x * y * z * frames, 2**18, 2**20))
    batch = min(s.batch_size, per_epoch)
    steps = max(1, per_epoch // batch)
    batch = max(1, batch // ranks)  # per rank: a step sees what one process's step would
    cells = coarse_cells((x, y, z))
    sampler = CellSampler(cells, gen)
    if s.sampling == "density":
        sampler.set_weights(density_weights(vol_dev, cells, value_range))
    draw = _Draws(sampler, gen, device, times, cfg.time_encoding, working)
    fused = _fused_step(model, working, value_range, s.loss, device)
    # Fused Adam: one pass over each parameter (the latent grid is most of them), 3x faster on the
    # CPU than the default per-tensor loop; split over two threads it measured no faster (the
    # pass is bound by memory bandwidth).
    opt = torch.optim.Adam(params, lr=s.lr, fused=True)
    rate = (LatentRate(s.rate, model.latent, s.seed, graph=fused is None)
            if s.rate is not None and cfg.latent_features else None)

    def next_batch():
        """A batch's positions (and frames); planned for the fused step. Drawn in the order the
        steps take them, so the random stream is the same whether or not it ran ahead."""
        u, frame = draw.positions(batch)
        return u, frame, fused.plan(u, frame, *draw.frame_inputs(frame)) if fused is not None else None

    best_state, best_loss, best_mse = None, math.inf, math.inf
    history: list[float] = []
    t0 = clock()
    stopped, epoch, samples = "epochs", 0, 0

    def fraction_done(epoch_progress: float) -> float:
        by_time = (clock() - t0) / s.time_limit if s.time_limit else 0.0
        return min(1.0, max(epoch_progress / s.epochs, by_time))

    def out_of_time() -> bool:
        return s.time_limit is not None and clock() - t0 >= s.time_limit

    def before_step(epoch_progress: float) -> tuple[str | None, float]:
        """Whether to stop, and the schedule's position: agreed by all ranks (rank 0's clock)."""
        stop = "cancelled" if should_stop is not None and should_stop() else "time limit" if out_of_time() else None
        frac = fraction_done(epoch_progress)
        if group is None:
            return stop, frac
        flags = group.sum_(torch.tensor([stop == "cancelled", stop == "time limit", frac if group.leader else 0.0],
                                        dtype=torch.float64))
        return ("cancelled" if flags[0] > 0 else "time limit" if flags[1] > 0 else None), float(flags[2])

    for epoch in range(1, s.epochs + 1):
        if s.sampling == "adaptive" and epoch > 1 and (epoch - 1) % s.resample_every == 0:
            with _torch_threads(fused.threads if fused is not None else torch.get_num_threads()):
                sampler.set_weights(_error_grid(model, vol_dev, cells, gen, device, draw, value_range))
            # Losses under the new distribution are not comparable with earlier ones: pick the
            # best model among epochs sampled the same way.
            best_loss = math.inf
        total, total_mse, done = 0.0, 0.0, 0
        model.train()
        upcoming = None
        for step in range(steps):
            stop, frac = before_step(epoch - 1 + step / steps)
            if stop is not None:
                stopped = stop
                break
            if step == 0:
                first_frac = frac
            lr = _lr_at(s, frac)
            for g in opt.param_groups:
                g["lr"] = lr
            u, frame, planned = upcoming.result() if upcoming is not None else next_batch()
            upcoming = None
            table = rate.forward_table(frac) if rate is not None else None
            if fused is not None:
                step_loss, step_mse = fused(planned, table)
            else:
                diff = draw.predict(model, u, frame, table) - reference_at(vol_dev, u, frame, value_range)
                loss = diff.abs().mean() if s.loss == "l1" else (diff * diff).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                step_loss, step_mse = float(loss.detach()), float((diff.detach() ** 2).mean())
            if rate is not None:
                rate.add_gradient()
            if group is not None:
                step_loss, step_mse = group.average_gradients(params, step_loss, step_mse)
            if fused is not None and step + 1 < steps:  # the next draws and sort while Adam runs
                upcoming = pool().submit(next_batch)
            opt.step()
            if rate is not None:
                rate.control()
            total += step_loss
            total_mse += step_mse
            done += 1
        if upcoming is not None:  # drawn for a step a stop request cancelled
            upcoming.result()
        if done == 0:  # stopped before this epoch trained anything
            epoch -= 1
            break
        samples += done * batch * ranks
        ep_loss, ep_mse = total / done, total_mse / done
        history.append(ep_loss)
        # With a rate term, only epochs trained on the rounded grid, at the size the budget
        # allows, are candidates (an early epoch is better only by spending more bits).
        candidate = rate is None or first_frac >= s.rate.hard_from
        if rate is not None and not candidate:
            best_loss = math.inf
        if candidate and ep_loss < best_loss:
            best_loss, best_mse = ep_loss, ep_mse
            best_state = copy.deepcopy(model.state_dict())
        elapsed = clock() - t0
        frac = fraction_done(epoch)
        if progress is not None:
            eta = elapsed / max(frac, 1e-9) * (1 - frac)
            progress(Progress(epoch, s.epochs, ep_loss, _psnr(ep_mse), elapsed, eta, frac, frames))
        if on_epoch is not None and stopped == "epochs":
            model.eval()
            on_epoch(model, epoch)
        if stopped != "epochs":
            break
        if working.rotating and not out_of_time():
            working.rotate()
            if s.sampling == "density":
                sampler.set_weights(density_weights(vol_dev, cells, value_range))
    if best_state is not None:
        model.load_state_dict(best_state)
    elif history:  # no candidate epoch (a rate-trained run stopped early): the last one's numbers
        best_loss, best_mse = history[-1], ep_mse
    seconds = clock() - t0
    model.eval()
    summary = None if rate is None else {"lambda": rate.lam, "bits_per_value": rate.bits_per_value,
                                         "step": s.rate.step}
    return TrainResult(model.cpu(), epoch, seconds, best_loss, _psnr(best_mse),
                       samples / max(seconds, 1e-9), stopped, history, summary)


def _fused_step(model: FVSRN, working: WorkingSet, value_range, loss: str, device):
    """On the CPU, the step that runs forward, loss and backward in one numba kernel per
    thread (core/train/cpu_step.py); None on a GPU, where autograd's kernels are the fast path."""
    if device.type != "cpu":
        return None
    step = FusedStep(model, working.data, value_range, loss, torch.get_num_threads())
    step.warm_up()
    torch.set_num_threads(1)  # PyTorch's own threads (Adam, the draws) would contend with it
    return step


@contextmanager
def _torch_threads(n: int):
    """PyTorch on n threads for a while (the error grid's large batches), then as before."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _psnr(mse: float) -> float:
    return float(-10.0 * math.log10(max(mse, 1e-20)))


class _Draws:
    """Training samples: positions from the sampler and, for a sequence, a uniformly drawn
    training frame per sample with its keyframe pair and time input. A single volume draws no
    frames, so its random stream (and result for a seed) is what it always was."""

    def __init__(self, sampler: CellSampler, gen: torch.Generator, device, times: FrameTimes | None,
                 time_encoding: str, working: WorkingSet):
        self.sampler, self.gen, self.device, self.working = sampler, gen, device, working
        self.keys = None
        if times is not None:
            self.keys = tuple(k.to(device) for k in times.keys(time_encoding))
            self.direct = time_encoding == "direct"

    def frames_for(self, n: int) -> torch.Tensor | None:
        """A working-set slot per sample (the reference's frame index); `predict` looks up which
        training frame sits in it."""
        if self.keys is None:
            return None
        return torch.randint(self.working.slots, (n,), generator=self.gen).to(self.device)

    def positions(self, n: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        u = self.sampler.draw(n).to(self.device)
        return u, self.frames_for(n)

    def frame_inputs(self, frame: torch.Tensor | None) -> tuple:
        """Each sample's keyframe, the next keyframe's weight and its time input (None for
        time encodings without one), from its working-set slot; () for a single volume."""
        if frame is None:
            return ()
        which = self.working.resident.to(self.device)[frame] if self.working.rotating else frame
        key, wkey, tn = (k[which] for k in self.keys)
        return key, wkey, tn if self.direct else None

    def predict(self, model: FVSRN, u: torch.Tensor, frame: torch.Tensor | None,
                table: torch.Tensor | None = None) -> torch.Tensor:
        if frame is None:
            return model(u, table=table)
        key, wkey, tn = self.frame_inputs(frame)
        return model(u, tn, key, wkey, table)


@torch.no_grad()
def _error_grid(model: FVSRN, vol: torch.Tensor, cells, gen, device, draw: _Draws, value_range) -> torch.Tensor:
    """Mean |error| per coarse cell from 8 random positions per cell (paper sec. 5.4); for a
    sequence each position in a random training frame."""
    cz, cy, cx = cells
    n = cz * cy * cx
    idx = torch.arange(n).repeat_interleave(8)
    iz, iy, ix = idx // (cy * cx), (idx // cx) % cy, idx % cx
    base = torch.stack([ix, iy, iz], 1).float()
    u = ((base + torch.rand(base.shape, generator=gen)) / torch.tensor([cx, cy, cz])).to(device)
    err = torch.empty(u.shape[0], device=device)
    for i in range(0, u.shape[0], 1 << 18):
        uu = u[i:i + (1 << 18)]
        ff = draw.frames_for(uu.shape[0])
        err[i:i + (1 << 18)] = (draw.predict(model, uu, ff) - reference_at(vol, uu, ff, value_range)).abs()
    return err.cpu().reshape(n, 8).mean(1).reshape(cz, cy, cx)
