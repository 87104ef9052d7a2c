"""Training throughput on the CPU: core/trainer.py against a plain PyTorch fp32 step of the same
network (nn.Linear, the activation as written, latent interpolation by indexing: what autograd
makes of the textbook model), side by side in one run, for the default and the 6x48 networks;
the share of the machine's FMA peak (benchmarks/fma_peak.py); and where a step's time goes
(torch.profiler, the default network).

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

from neuvol.core.config import NetworkConfig  # noqa: E402
from neuvol.core.model import FVSRN, trilinear_corners  # noqa: E402
from neuvol.core.trainer import TrainSettings, reference_at, train  # noqa: E402
from neuvol.core.volume_io import read_volume  # noqa: E402

BATCH = 16384


def plain_step(cfg: NetworkConfig, vol: torch.Tensor):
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
        loss = (layers[-1](h)[:, 0] - reference_at(vol, u)).abs().mean()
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--volume", default="engine_256x256x128_uint8")
    parser.add_argument("--seconds", type=float, default=20.0, help="per measurement")
    args = parser.parse_args()
    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    volume = read_volume(ROOT.parent / "shared" / "data" / "volumes" / f"{args.volume}.raw")
    lo, hi = float(volume.data.min()), float(volume.data.max())
    normalised = ((volume.data.astype(np.float32) - lo) / (hi - lo)).astype(np.float32)
    vol = torch.from_numpy(normalised)
    peak = fma_peak_flops(threads)
    print(f"{args.volume}, batch {BATCH}, {threads} threads, FMA peak {peak / 1e9:.0f} GFLOP/s")
    print("| network | neuvol trainer M samples/s | plain PyTorch M samples/s | ratio | share of peak |")
    print("|---|---:|---:|---:|---:|")
    for cfg in (NetworkConfig(), NetworkConfig(channels=48, hidden_layers=6)):
        result = train(normalised, cfg, TrainSettings(epochs=10_000, time_limit=args.seconds, threads=threads))
        ours = result.samples_per_second
        ref = rate(plain_step(cfg, vol), args.seconds)
        flops = 3 * 2 * sum(o * i for o, i in cfg.layer_shapes())  # forward, input and weight gradients
        print(f"| {cfg.hidden_layers}x{cfg.channels} | {ours / 1e6:.2f} | {ref / 1e6:.2f} | {ours / ref:.2f}x "
              f"| {ours * flops / peak:.1%} |")

    from torch.profiler import ProfilerActivity, profile

    cfg = NetworkConfig()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        train(normalised, cfg, TrainSettings(epochs=1, samples_per_epoch=BATCH * 20, threads=threads))
    print()
    print("Where a default-network training step's time goes (torch.profiler, self CPU time):")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
    return 0


if __name__ == "__main__":
    sys.exit(main())
