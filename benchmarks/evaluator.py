"""CPU point-sampling throughput: the compiled evaluator (forward, and forward + adjoint
gradient) vs PyTorch fp32 on the same weights, side by side in one run (the ratio is what to
read; the machine is noisy), and the share of the machine's own FMA peak (benchmarks/fma_peak.py).

    python benchmarks/evaluator.py [--asset X.nvol] [--samples 4000000] [--repeats 3]
"""
from __future__ import annotations

import argparse
import os
import time

import numba
import numpy as np
import torch
from fma_peak import fma_peak_flops

from neuvol.core.asset.format import Asset, LatentGrid, load_asset
from neuvol.core.model.config import NetworkConfig
from neuvol.core.evaluation.evaluator import Evaluator
from neuvol.core.model.torch_fvsrn import FVSRN


def random_asset(cfg: NetworkConfig) -> Asset:
    rng = np.random.default_rng(0)
    weights = [(rng.standard_normal((o, i)) / np.sqrt(i)).astype(np.float16) for o, i in cfg.layer_shapes()]
    biases = [(rng.standard_normal(o) * 0.1).astype(np.float16) for o, _ in cfg.layer_shapes()]
    rx, ry, rz = cfg.latent_res
    grid = LatentGrid.quantise(rng.standard_normal((cfg.latent_features, rz, ry, rx)))
    return Asset(cfg, weights, biases, [grid], [0.0], (0.0, 1.0), (256, 256, 256))


def torch_model(asset: Asset) -> FVSRN:
    cfg = asset.config
    m = FVSRN(cfg)
    with torch.no_grad():
        for layer, w, b in zip(m.layers, asset.weights, asset.biases):
            layer.weight.copy_(torch.from_numpy(w.astype(np.float32)))
            layer.bias.copy_(torch.from_numpy(b.astype(np.float32)))
        f = cfg.latent_features
        m.latent.copy_(torch.from_numpy(asset.grids[0].dequantised().reshape(f, -1).T[None].copy()))
    return m.eval()


def best_rate(fn, n: int, repeats: int) -> float:
    fn()
    best = 0.0
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = max(best, n / (time.perf_counter() - t))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--asset")
    ap.add_argument("--samples", type=int, default=4_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    asset = load_asset(args.asset) if args.asset else random_asset(NetworkConfig())
    u = np.random.default_rng(1).random((args.samples, 3), dtype=np.float32)
    tm = torch_model(asset)
    ut = torch.from_numpy(u)
    cores = len(os.sched_getaffinity(0))
    cfg = asset.config
    flops = 2 * sum(o * i for o, i in cfg.layer_shapes())  # per sample, the layers' multiply-adds
    rows = []
    for threads in sorted({1, cores}):
        numba.set_num_threads(threads)
        torch.set_num_threads(threads)
        peak = fma_peak_flops(threads)
        ev = Evaluator(asset, parallel=threads > 1)  # parallel: the evaluator's pool, one thread per core
        ours = best_rate(lambda: ev.sample(u), len(u), args.repeats)
        ours_grad = best_rate(lambda: ev.sample_with_gradient(u), len(u), args.repeats)

        def torch_forward():
            with torch.no_grad():
                for i in range(0, len(ut), 1 << 18):
                    tm(ut[i:i + (1 << 18)]).clamp_(0, 1)

        def torch_gradient():
            for i in range(0, len(ut), 1 << 18):
                x = ut[i:i + (1 << 18)].clone().requires_grad_(True)
                torch.autograd.grad(tm(x).sum(), x)
        ref = best_rate(torch_forward, len(u), args.repeats)
        ref_grad = best_rate(torch_gradient, len(u), args.repeats)
        rows.append((threads, peak, ours, ref, ours_grad, ref_grad))
    print(f"network {cfg.hidden_layers}x{cfg.channels} {cfg.activation}, latent {cfg.latent_res}x{cfg.latent_features}, "
          f"{flops} FLOP/sample in the layers, {args.samples} samples, best of {args.repeats}")
    print("| threads | FMA peak GFLOP/s | forward M/s | PyTorch M/s | ratio | share of peak "
          "| + adjoint gradient M/s | PyTorch autograd M/s | ratio |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for threads, peak, ours, ref, ours_grad, ref_grad in rows:
        print(f"| {threads} | {peak / 1e9:.0f} | {ours / 1e6:.2f} | {ref / 1e6:.2f} | {ours / ref:.1f}x "
              f"| {ours * flops / peak:.0%} | {ours_grad / 1e6:.2f} | {ref_grad / 1e6:.2f} | {ours_grad / ref_grad:.1f}x |")


if __name__ == "__main__":
    main()
