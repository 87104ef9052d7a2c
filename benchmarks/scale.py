"""Scale: peak memory and wall time of `neuvol compress` against the number of frames of a smoke
cache and against the size of a scan, with the time limit fixed; and one asset trained by two
processes (torchrun, gloo) against one.

Inputs are made from the real data in ../shared/data into a scratch folder (never the repo):
- frames: the smoke plume (60 VDB frames), 2x upsampled in space to the issue's 122x186x122
  float32 and linearly resampled in time to 30, 60, 120 and 240 frames (11 MB each);
- scans: bonsai 256^3 uint8, trilinearly upsampled to 512^3 and 1024^3 (1 GB).
Each run is its own `neuvol compress` process; peak memory is the process's peak resident set
(what a batch system accounts), wall time the whole command (start, scan, load, train,
evaluate, save).

    python benchmarks/scale.py [--scratch /tmp/neuvol-scale] [--time-limit 30] [--only frames|volumes|distributed]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT.parent))

from neuvol.core.volume.sequence import read_sequence  # noqa: E402
from neuvol.core.volume.files import read_volume  # noqa: E402

PLUME = SHARED / "sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb"
BONSAI = SHARED / "volumes/bonsai_256x256x256_uint8.raw"


def upsample2(frame: np.ndarray) -> np.ndarray:
    """2x trilinear upsampling with voxel-centre alignment (what a finer simulation resembles)."""
    out = frame
    for axis in range(3):
        n = out.shape[axis]
        src = np.clip((np.arange(2 * n) + 0.5) / 2 - 0.5, 0, n - 1)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n - 1)
        w = (src - i0).astype(np.float32)
        shape = [1, 1, 1]
        shape[axis] = -1
        w = w.reshape(shape)
        out = np.take(out, i0, axis=axis) * (1 - w) + np.take(out, i1, axis=axis) * w
    return out.astype(np.float32)


def make_frames(scratch: Path, count: int) -> str:
    folder = scratch / f"plume{count}"
    pattern = folder / "f_####_122x186x122_float32.raw"
    if (folder / "done").exists():
        return str(pattern)
    folder.mkdir(parents=True, exist_ok=True)
    seq = read_sequence(PLUME)
    frames = seq.data.astype(np.float32)
    t = np.linspace(0, len(frames) - 1, count)
    for k, tk in enumerate(t):
        a = int(np.floor(tk))
        b = min(a + 1, len(frames) - 1)
        w = np.float32(tk - a)
        f = upsample2(frames[a] * (1 - w) + frames[b] * w)  # the union box 61x93x61, doubled
        assert f.shape == (122, 186, 122), f.shape
        f.tofile(folder / f"f_{k:04d}_122x186x122_float32.raw")
    (folder / "done").touch()
    return str(pattern)


def make_scan(scratch: Path, n: int) -> str:
    path = scratch / f"bonsai_{n}x{n}x{n}_uint8.raw"
    if path.exists():
        return str(path)
    src = read_volume(BONSAI).data.astype(np.float32)
    factor = n // 256
    out = np.lib.format.open_memmap(scratch / "tmp.npy", mode="w+", dtype=np.uint8, shape=(n, n, n))
    coords = [np.clip((np.arange(n) + 0.5) / factor - 0.5, 0, 255) for _ in range(3)]
    (zc, yc, xc) = coords
    y0, x0 = np.floor(yc).astype(int), np.floor(xc).astype(int)
    y1, x1 = np.minimum(y0 + 1, 255), np.minimum(x0 + 1, 255)
    wy, wx = (yc - y0)[:, None], (xc - x0)[None, :]
    for z in range(n):
        a = int(np.floor(zc[z]))
        b = min(a + 1, 255)
        wz = zc[z] - a
        s = src[a] * (1 - wz) + src[b] * wz
        s = (s[y0][:, x0] * (1 - wx) + s[y0][:, x1] * wx) * (1 - wy) + (s[y1][:, x0] * (1 - wx) + s[y1][:, x1] * wx) * wy
        out[z] = np.clip(np.rint(s), 0, 255).astype(np.uint8)
    out.flush()
    del out
    np.load(scratch / "tmp.npy", mmap_mode="r").tofile(path)
    (scratch / "tmp.npy").unlink()
    return str(path)


def compress(prefix: list[str], source: str, out: Path, extra: list[str]) -> dict:
    cmd = prefix + ["compress", source, "-o", str(out), "--progress", "none", "--json"] + extra
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr.strip()[-500:]}")
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    summary["wall_s"] = wall
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scratch", default="/tmp/neuvol-scale")
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--only", choices=("frames", "volumes", "distributed"))
    args = ap.parse_args()
    scratch = Path(args.scratch)
    scratch.mkdir(parents=True, exist_ok=True)
    lone = [sys.executable, "-m", "neuvol.core.cli"]
    limit = ["--time-limit", str(args.time_limit)]
    print(f"# neuvol compress at scale, --time-limit {args.time_limit:g} s; machine: {os.cpu_count()} cores, "
          f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB; load average before: "
          f"{os.getloadavg()[0]:.2f}\n")
    if args.only in (None, "frames"):
        print("## Frames of a smoke cache (122x186x122 float32, 11 MB a frame), ratio 1:200\n")
        print("| frames | source | memory limit | resident frames | peak memory | wall | train | PSNR (95% interval) |")
        print("|---:|---:|---:|---:|---:|---:|---:|---|")
        for count in (30, 60, 120, 240):
            pattern = make_frames(scratch, count)
            for memory in ("default", "1G"):
                extra = limit + ["--ratio", "200"] + ([] if memory == "default" else ["--memory-limit", memory])
                s = compress(lone, pattern, scratch / "f.nvol", extra)
                ci = s["evaluation"].get("psnr_db_ci95")
                print(f"| {count} | {s['original_bytes'] / 2**20:.0f} MiB | {memory} | {s['memory']['resident_frames']}"
                      f"/{s['memory']['training_frames']} | {s['memory']['peak_resident_bytes'] / 2**20:.0f} MiB | "
                      f"{s['wall_s']:.0f} s | {s['train_seconds']:.0f} s | {s['psnr_db']:.2f}"
                      f"{f' ({ci[0]:.2f}-{ci[1]:.2f})' if ci else ''} |", flush=True)
        print()
    if args.only in (None, "volumes"):
        print("## Scans (bonsai, trilinearly upsampled; uint8), ratio 1:100\n")
        print("| size | source | peak memory | peak / source | wall | train | PSNR (every voxel) |")
        print("|---:|---:|---:|---:|---:|---:|---:|")
        for n in (256, 512, 1024):
            path = make_scan(scratch, n) if n > 256 else str(BONSAI)
            s = compress(lone, path, scratch / "v.nvol", limit + ["--ratio", "100"])
            peak = s["memory"]["peak_resident_bytes"]
            print(f"| {n}^3 | {n ** 3 / 2**20:.0f} MiB | {peak / 2**20:.0f} MiB | {peak / n ** 3:.2f} | "
                  f"{s['wall_s']:.0f} s | {s['train_seconds']:.0f} s | {s['psnr_db']:.2f} |", flush=True)
        print()
    if args.only in (None, "distributed"):
        print("## One asset from two processes (torchrun, gloo, CPU) vs one; plume 60 frames 64x96x64, 1:200\n")
        print("| processes | threads each | samples/s | epochs | train | PSNR |")
        print("|---:|---:|---:|---:|---:|---:|")
        torchrun = str(Path(sys.executable).with_name("torchrun"))
        for name, prefix, threads in (("1", lone, os.cpu_count()),
                                      ("2", [torchrun, "--standalone", "--nproc-per-node", "2", "-m",
                                             "neuvol.core.cli"], max(1, os.cpu_count() // 2))):
            s = compress(prefix, str(PLUME), scratch / "d.nvol", limit + ["--ratio", "200"])
            from neuvol.core.asset.format import load_asset

            t = load_asset(scratch / "d.nvol").header["training"]
            print(f"| {name} | {threads} | {t['samples_per_second'] / 1e6:.2f} M | {s['epochs']} | "
                  f"{s['train_seconds']:.0f} s | {s['psnr_db']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
