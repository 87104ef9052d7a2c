"""GPU check of the CUDA backend (run by tests/gpu/gpu_check.sh on a machine with an NVIDIA GPU).

1. point sampling vs the numpy/numba evaluator (max error <= 1e-2 of the range), gradients too;
2. CUDA images vs the CPU renderer on the same asset and camera (max |ΔRGBA| <= 2e-2, PSNR >= 40 dB);
3. timings: the fused sampling kernel vs PyTorch fp32 / fp16 of the same network on the same
   samples (paper Fig. 4 shapes), and 1024² DVR frame times of a 256³ asset.

The asset is synthetic (random network of the product's init, smooth random latent grid, output
layer rescaled so the field spans [0, 1]): correctness and speed do not depend on training.
Exit status 1 when a correctness threshold is missed. Full numbers go to $OUT/gpu_check.json.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

from neuvol.core.backends import cuda_driver
from neuvol.core.backends.cuda_frontend import GpuEvaluator, GpuRenderer
from neuvol.core.asset.format import Asset, LatentGrid
from neuvol.core.asset.bricks import compute_brick_grid
from neuvol.core.render.camera import Camera
from neuvol.core.model.config import NetworkConfig
from neuvol.core.evaluation.evaluator import AssetField, Evaluator
from neuvol.core.render.field import fd_gradient
from neuvol.core.render.cpu_renderer import RenderSettings, render
from neuvol.core.render.transfer import resolve_tf

RESULTS: dict = {"checks": [], "timings": []}
FAILED: list[str] = []


def log(msg: str) -> None:
    print(msg, flush=True)


def check(name: str, value: float, limit: float, higher_is_better: bool = False) -> None:
    ok = value >= limit if higher_is_better else value <= limit
    RESULTS["checks"].append({"name": name, "value": value, "limit": limit, "ok": bool(ok)})
    log(f"  {'ok  ' if ok else 'FAIL'} {name}: {value:.3g} ({'>=' if higher_is_better else '<='} {limit})")
    if not ok:
        FAILED.append(name)


def synthetic_asset(cfg: NetworkConfig, dims=(256, 256, 256), seed: int = 0) -> Asset:
    rng = np.random.default_rng(seed)
    weights, biases = [], []
    for out, inp in cfg.layer_shapes():
        bound = math.sqrt(6.0 / inp)
        weights.append(rng.uniform(-bound, bound, (out, inp)).astype(np.float16))
        biases.append(rng.uniform(-0.1, 0.1, out).astype(np.float16))
    rx, ry, rz = cfg.latent_res
    grids = []
    if cfg.latent_features:
        raw = rng.standard_normal((cfg.latent_features, rz, ry, rx)).astype(np.float32)
        from scipy.ndimage import gaussian_filter

        raw = gaussian_filter(raw, sigma=(0, 1.5, 1.5, 1.5))
        grids.append(LatentGrid.quantise(raw / raw.std()))
    asset = Asset(cfg, weights, biases, grids, [0.0], (0.0, 1.0), tuple(dims))
    # Rescale the output layer (exactly, in float16) so the field spans [0, 1] with empty space.
    u = rng.random((65536, 3), dtype=np.float32)
    y = Evaluator(asset).sample_raw(u)
    lo, hi = np.percentile(y, [40, 99.5])
    s = 1.2 / max(hi - lo, 1e-6)
    weights[-1] = (weights[-1].astype(np.float32) * s).astype(np.float16)
    biases[-1] = ((biases[-1].astype(np.float32) - lo) * s - 0.2).astype(np.float16)
    return Asset(cfg, weights, biases, grids, [0.0], (0.0, 1.0), tuple(dims))


def point_sampling(asset: Asset) -> None:
    log("point sampling vs core/evaluation/evaluator.py")
    rng = np.random.default_rng(1)
    u = rng.random((1 << 20, 3), dtype=np.float32)
    ref = Evaluator(asset).sample(u)
    for acc in (True, False):
        gpu = GpuEvaluator(asset, DEVICE, fp32_accum=acc).sample(u)
        assert np.isfinite(gpu).all()
        check(f"sample max |err| ({'fp32' if acc else 'fp16'} accumulation)", float(np.abs(gpu - ref).max()),
              1e-2 if acc else 2e-2)
    ug = u[:65536]
    ev = GpuEvaluator(asset, DEVICE)
    v_cpu, g_cpu = Evaluator(asset).sample_with_gradient(ug)
    v_gpu, g_gpu = ev.sample_with_gradient(ug, method="adjoint")
    scale = float(np.abs(g_cpu).max())
    check("adjoint value max |err|", float(np.abs(v_gpu - v_cpu).max()), 1e-2)
    check("adjoint gradient 99th pct |err| / max |g|", float(np.percentile(np.abs(g_gpu - g_cpu), 99)) / scale, 2e-2)
    v_fd, g_fd = fd_gradient(AssetField(asset), ug)
    _, g_gfd = ev.sample_with_gradient(ug, method="fd")
    check("fd gradient 99th pct |err| / max |g|", float(np.percentile(np.abs(g_gfd - g_fd), 99)) / scale, 2e-2)


def add_bricks(asset: Asset) -> Asset:
    from neuvol.core.evaluation.evaluator import voxel_centres

    x, y, z = asset.dims
    values = GpuEvaluator(asset, DEVICE).sample(voxel_centres(asset.dims)).reshape(z, y, x)
    asset.bricks = compute_brick_grid(values)
    log(f"  brick grid {asset.bricks.minmax.shape[:3]}, field mean {values.mean():.3f}, "
        f"> 0.5: {(values > 0.5).mean():.1%}")
    return asset


def camera(asset: Asset, size: int, yaw: float = 35.0) -> tuple[Camera, np.ndarray]:
    box = asset.normalised_to_world()
    centre = (box @ np.array([0.5, 0.5, 0.5, 1.0]))[:3]
    cam = Camera.orbit(yaw, 25.0, 2.0 * max(asset.dims), 40.0, size, size, target=centre)
    return cam, box


def images(asset: Asset) -> None:
    log("CUDA images vs the CPU renderer")
    tf = resolve_tf("bone")
    cases = [("dvr", RenderSettings(mode="dvr"), 192), ("dvr shaded fd", RenderSettings(mode="dvr", shading=True), 128),
             ("dvr shaded adjoint", RenderSettings(mode="dvr", shading=True, gradient_method="adjoint"), 128),
             ("iso fd", RenderSettings(mode="iso"), 160), ("iso adjoint", RenderSettings(mode="iso", gradient_method="adjoint"), 160)]
    rr = GpuRenderer(asset, DEVICE)
    for name, settings, size in cases:
        cam, box = camera(asset, size)
        t0 = time.perf_counter()
        cpu = render(AssetField(asset), cam, tf, settings, box)
        t_cpu = time.perf_counter() - t0
        gpu = rr.render(cam, tf, settings, box)
        a, b = np.clip(cpu.rgba, 0, 1), np.clip(gpu.rgba, 0, 1)
        diff = float(np.abs(a - b).max())
        mse = float(np.mean((a - b) ** 2))
        psnr = 99.0 if mse == 0 else 10 * math.log10(1.0 / mse)
        finite = np.isfinite(cpu.depth) & np.isfinite(gpu.depth)
        same_hit = float(np.mean(np.isfinite(cpu.depth) == np.isfinite(gpu.depth)))
        log(f"  {name} {size}²: CPU {t_cpu:.1f} s, CUDA kernel {rr.last_ms:.2f} ms, coverage {np.mean(a[..., 3] > 0):.1%}, "
            f"depth hit agreement {same_hit:.2%}, median |Δdepth| {np.median(np.abs(cpu.depth - gpu.depth)[finite]) if finite.any() else 0:.3g}")
        check(f"{name}: max |ΔRGBA|", diff, 2e-2)
        check(f"{name}: PSNR dB", psnr, 40.0, higher_is_better=True)
        np.save(os.path.join(OUT, f"img_{name.replace(' ', '_')}.npy"), np.stack([cpu.rgba, gpu.rgba])) if OUT else None


def torch_network(asset: Asset, half: bool):
    import torch

    from neuvol.core.model.torch_fvsrn import FVSRN

    cfg = asset.config
    m = FVSRN(cfg).cuda()
    with torch.no_grad():
        for layer, w, b in zip(m.layers, asset.weights, asset.biases):
            layer.weight.copy_(torch.from_numpy(w.astype(np.float32)))
            layer.bias.copy_(torch.from_numpy(b.astype(np.float32)))
        if cfg.latent_features:
            t = asset.grids[0].dequantised().transpose(1, 2, 3, 0).reshape(1, -1, cfg.latent_features)
            m.latent.copy_(torch.from_numpy(np.ascontiguousarray(t)))
    return m.half() if half else m


def time_torch(model, u, half: bool) -> float:
    import torch

    x = u.half() if half else u
    with torch.inference_mode():
        for _ in range(3):
            model(x)
        torch.cuda.synchronize()
        times = []
        for _ in range(10):
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            model(x)
            e.record()
            e.synchronize()
            times.append(s.elapsed_time(e))
    return float(np.median(times))


def timings() -> None:
    import torch

    log("fused kernel vs PyTorch, 2^22 samples (median of 10, CUDA events)")
    n = 1 << 22
    rng = np.random.default_rng(2)
    u = rng.random((n, 3), dtype=np.float32)
    u_t = torch.from_numpy(u).cuda()
    rows = []
    for c, layers in ((32, 4), (48, 6), (128, 2), (32, 3)):
        asset = synthetic_asset(NetworkConfig(channels=c, hidden_layers=layers), dims=(64, 64, 64), seed=c + layers)
        row = {"shape": f"{layers}x{c}"}
        for acc in (True, False):
            ev = GpuEvaluator(asset, DEVICE, fp32_accum=acc)
            du, dv = DEVICE.to_device(u), DEVICE.alloc(4 * n)
            ev.launch_sample(du, n, dv)
            DEVICE.synchronize()
            row["fused_acc32" if acc else "fused_acc16"] = DEVICE.timed(lambda: ev.launch_sample(du, n, dv))
            if acc:  # same samples, same answer as PyTorch?
                ref = np.clip(torch_network(asset, False)(u_t[:65536]).detach().cpu().numpy(), 0, 1)
                row["max_err_vs_torch"] = float(np.abs(dv.download(np.float32, (n,))[:65536] - ref).max())
            du.free()
            dv.free()
        row["torch_fp32"] = time_torch(torch_network(asset, False), u_t, False)
        row["torch_fp16"] = time_torch(torch_network(asset, True), u_t, True)
        row["speedup_fp32"] = row["torch_fp32"] / row["fused_acc32"]
        row["speedup_fp16"] = row["torch_fp16"] / row["fused_acc32"]
        row["gsamples_per_s"] = n / row["fused_acc32"] / 1e6
        rows.append(row)
        RESULTS["timings"].append(row)
    log(f"  {'network':<8} {'fused fp32acc':>13} {'fused fp16acc':>13} {'torch fp32':>10} {'torch fp16':>10} "
        f"{'x fp32':>7} {'x fp16':>7} {'Gsamp/s':>8} {'|err| vs torch':>14}")
    for r in rows:
        log(f"  {r['shape']:<8} {r['fused_acc32']:>10.3f} ms {r['fused_acc16']:>10.3f} ms {r['torch_fp32']:>7.3f} ms "
            f"{r['torch_fp16']:>7.3f} ms {r['speedup_fp32']:>7.1f} {r['speedup_fp16']:>7.1f} {r['gsamples_per_s']:>8.2f} "
            f"{r['max_err_vs_torch']:>14.2e}")


def frame_times(asset: Asset) -> None:
    log("1024² frames of the 256³ default asset (median of 10)")
    tf = resolve_tf("bone")
    cam, box = camera(asset, 1024)
    rows = []
    for name, settings, acc in (("dvr", RenderSettings(mode="dvr"), True), ("dvr fp16acc", RenderSettings(mode="dvr"), False),
                                ("dvr no skipping", RenderSettings(mode="dvr", empty_space_skipping=False), True),
                                ("dvr shaded adjoint", RenderSettings(mode="dvr", shading=True, gradient_method="adjoint"), True),
                                ("iso fd", RenderSettings(mode="iso"), True), ("iso adjoint", RenderSettings(mode="iso", gradient_method="adjoint"), True)):
        rr = GpuRenderer(asset, DEVICE, fp32_accum=acc)
        launch = rr.prepare(cam, tf, settings, box)
        launch()
        DEVICE.synchronize()
        ms = DEVICE.timed(launch, repeats=10)
        rows.append({"mode": name, "ms": ms})
        RESULTS["timings"].append({"frame": name, "ms": ms, "size": 1024})
        log(f"  {name:<20} {ms:8.2f} ms")


def main() -> int:
    global DEVICE, OUT
    OUT = os.environ.get("OUT", "")
    ok, desc = cuda_driver.cuda_status()
    log(f"device: {desc}")
    if not ok:
        return 2
    DEVICE = cuda_driver.CudaDevice()
    RESULTS["device"] = desc
    t0 = time.perf_counter()
    asset = synthetic_asset(NetworkConfig())
    point_sampling(asset)
    add_bricks(asset)
    images(asset)
    log(f"correctness done in {time.perf_counter() - t0:.0f} s")
    timings()
    frame_times(asset)
    RESULTS["failed"] = FAILED
    if OUT:
        with open(os.path.join(OUT, "gpu_check.json"), "w") as f:
            json.dump(RESULTS, f, indent=1)
    log(f"{'ALL CHECKS PASSED' if not FAILED else 'FAILED: ' + ', '.join(FAILED)} ({time.perf_counter() - t0:.0f} s)")
    return 1 if FAILED else 0


DEVICE: cuda_driver.CudaDevice
OUT = ""

if __name__ == "__main__":
    sys.exit(main())
