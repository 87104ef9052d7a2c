"""Training throughput on the CPU, side by side in one run on the same volume and weights:
core/train/trainer.py with its fused numba step (what `neuvol compress` runs), the same trainer with
PyTorch autograd's step, and a textbook PyTorch fp32 step (nn.Linear, the activation as written,
latent interpolation by indexing), for the default and the 6x48 networks; samples/s, the ratio
against PyTorch, the share of the machine's FMA peak (benchmarks/fma_peak.py); and where a fused
step's time goes.

    python benchmarks/training.py [--volume engine_256x256x128_uint8] [--seconds 20]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent))

from fma_peak import fma_peak_flops  # noqa: E402

from neuvol.core.train import trainer  # noqa: E402
from neuvol.core.model.config import NetworkConfig  # noqa: E402
from neuvol.core.train.cpu_step import FusedStep  # noqa: E402
from neuvol.core.model.torch_fvsrn import FVSRN, trilinear_corners  # noqa: E402
from neuvol.core.train.sampling import CellSampler, coarse_cells  # noqa: E402
from neuvol.core.train.settings import TrainSettings  # noqa: E402
from neuvol.core.train.trainer import reference_at, train  # noqa: E402
from neuvol.core.volume.files import read_volume  # noqa: E402
from neuvol.core.train.working_set import TrainingFrames  # noqa: E402

BATCH = 16384


def plain_step(cfg: NetworkConfig, vol: torch.Tensor, value_range):
    """One textbook PyTorch training step of the same network (returns a callable)."""
    model = FVSRN(cfg)
    layers = model.layers

    def act(x):
        if cfg.activation == "snakealt":
            return 0.5 * x + torch.sin(x) ** 2
        if cfg.activation == "snake":
            return x + torch.sin(x) ** 2
        return torch.sin(x) if cfg.activation == "sine" else torch.relu(x)

    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    gen = torch.Generator().manual_seed(0)

    def step():
        u = torch.rand(BATCH, 3, generator=gen)
        idx, w = trilinear_corners(u, cfg.latent_res)
        latent = (model.latent[0][idx] * w[..., None]).sum(1)
        h = torch.cat([model.encode(u), latent], 1)
        for layer in layers[:-1]:
            h = act(layer(h))
        loss = (layers[-1](h)[:, 0] - reference_at(vol, u, None, value_range)).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def rate(step, seconds: float) -> float:
    step()
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        step()
        n += 1
    return n * BATCH / (time.perf_counter() - t)


def trainer_rate(frames: TrainingFrames, cfg: NetworkConfig, seconds: float, threads: int, fused: bool) -> float:
    """Samples/s of core/train/trainer.train for `seconds`, with its fused step or autograd's."""
    factory = trainer._fused_step
    if not fused:
        trainer._fused_step = lambda *args: None
    try:
        return train(frames, cfg, TrainSettings(epochs=10_000, time_limit=seconds, threads=threads)).samples_per_second
    finally:
        trainer._fused_step = factory


def step_breakdown(vol: torch.Tensor, value_range, cfg: NetworkConfig, threads: int, steps: int = 60) -> dict:
    """Milliseconds per step of the trainer's parts, one after the other: drawing positions, the
    fused step (sort, kernels on every thread, gradient hand-over) and PyTorch's fused Adam. (The
    trainer draws and sorts the next batch while Adam runs.)"""
    model = FVSRN(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=0.01, fused=True)
    step = FusedStep(model, vol[None], value_range, "l1", threads)
    gen = torch.Generator().manual_seed(0)
    sampler = CellSampler(coarse_cells(tuple(vol.shape[::-1])), gen)
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # as the trainer runs it
    spent = {"draw positions": 0.0, "fused step": 0.0, "Adam": 0.0}
    try:
        for i in range(steps + 5):
            t0 = time.perf_counter()
            u = sampler.draw(BATCH)
            t1 = time.perf_counter()
            step(step.plan(u))
            t2 = time.perf_counter()
            opt.step()
            t3 = time.perf_counter()
            if i >= 5:
                for key, dt in zip(spent, (t1 - t0, t2 - t1, t3 - t2)):
                    spent[key] += dt * 1e3 / steps
    finally:
        torch.set_num_threads(before)
    return spent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--volume", default="engine_256x256x128_uint8")
    parser.add_argument("--seconds", type=float, default=20.0, help="per measurement")
    args = parser.parse_args()
    threads = len(os.sched_getaffinity(0))
    volume = read_volume(ROOT.parent / "shared" / "data" / "volumes" / f"{args.volume}.raw")
    value_range = (float(volume.data.min()), float(volume.data.max()))
    # As `neuvol compress` trains: the frame in its source dtype, normalised where sampled.
    frames = TrainingFrames(1, volume.dims, lambda _: volume.data, value_range, volume.data.dtype)
    vol = torch.from_numpy(np.ascontiguousarray(volume.data))
    peak = fma_peak_flops(threads)
    print(f"{args.volume} ({volume.data.dtype}), batch {BATCH}, {threads} threads, "
          f"FMA peak {peak / 1e9:.0f} GFLOP/s, load average {os.getloadavg()[0]:.2f} at the start")
    print("| network | neuvol, fused step M samples/s | neuvol, autograd step | plain PyTorch | "
          "fused vs autograd | fused vs plain | share of peak |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    # The default network (32^3 latent grid), the 6x48 one, and the default with the grid
    # `neuvol compress --ratio 100` gives engine (what the compression table trains).
    for name, cfg in (("3x32", NetworkConfig()), ("6x48", NetworkConfig(channels=48, hidden_layers=6)),
                      ("3x32 at 1:100", NetworkConfig(latent_res=(22, 21, 10)))):
        ours = trainer_rate(frames, cfg, args.seconds, threads, fused=True)
        autograd = trainer_rate(frames, cfg, args.seconds, threads, fused=False)
        torch.set_num_threads(threads)
        plain = rate(plain_step(cfg, vol, value_range), args.seconds)
        flops = 3 * 2 * sum(o * i for o, i in cfg.layer_shapes())  # forward, input and weight gradients
        print(f"| {name}, grid {'x'.join(map(str, cfg.latent_res))} | {ours / 1e6:.2f} | {autograd / 1e6:.2f} | {plain / 1e6:.2f} "
              f"| {ours / autograd:.2f}x | {ours / plain:.2f}x | {ours * flops / peak:.1%} |")
    spent = step_breakdown(vol, value_range, NetworkConfig(), threads)
    total = sum(spent.values())
    print()
    print(f"Where a default-network step's {total:.2f} ms go ({BATCH / total / 1e3:.2f} M samples/s without "
          "the trainer's bookkeeping):")
    print("| part | ms | share |")
    print("|---|---:|---:|")
    for key, ms in spent.items():
        print(f"| {key} | {ms:.2f} | {ms / total:.0%} |")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
