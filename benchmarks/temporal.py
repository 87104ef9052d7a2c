"""A whole smoke sequence in one asset (paper sec. 8) against two ways to do without one.

    python benchmarks/temporal.py [--ratio 200] [--keyframe-every 10] [--train-every 2]
        [--time-limit 300] [--time-encoding latent] [--out benchmarks/results/temporal]

On ../shared/data/sequences/smoke_plume (60 VDB frames), every method gets the same bytes
(all frames' source voxel bytes / ratio) and is scored per frame with one PSNR convention: over
the data range of the whole sequence, at the voxel centres of the frames' common box, pooled
over frames as mean MSE first (../shared/docs/conventions.md):

- fv-srn: one asset, a latent grid every K-th frame, trained on every N-th frame (and the
  keyframes); frames it never saw measure interpolation in time.
- keyframe lerp (the paper's baseline): the original keyframe volumes, linearly interpolated
  in time. It stores those volumes uncompressed, so it uses far more bytes than the budget;
  its ratio is printed.
- per-frame assets: an independent asset for every frame, each frame's share of the bytes
  (equal split), the smallest network that fits (1x16, F=16), the same total training time.

Prints a markdown table, writes temporal.json and temporal.png (PSNR over frame number).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from neuvol.core import CompressSettings, compress, compress_sequence
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError
from neuvol.core.evaluation.evaluator import decode
from neuvol.core.evaluation.metrics import mse, psnr_from_mse
from neuvol.core.volume.sequence import parse_frames, place_in_box, read_sequence
from neuvol.core.volume.files import read_volume

REPO = Path(__file__).resolve().parents[1]

DEFAULT_PATTERN = REPO / ".." / "shared" / "data" / "sequences" / "smoke_plume" / "vdb" / "smoke_####_64x96x64.vdb"
PER_FRAME_NETWORK = NetworkConfig(channels=16, hidden_layers=1, latent_features=16)


def pooled(values: list[float], rng: float) -> float:
    return psnr_from_mse(float(np.mean(values)), rng)


def keyframe_lerp(seq, keys: list[float]) -> list[float]:
    """Per-frame MSE of interpolating the original keyframe volumes in time."""
    index = {n: i for i, n in enumerate(seq.frames)}
    out = []
    for i, n in enumerate(seq.frames):
        b = min(max(int(np.searchsorted(keys, n, side="right")), 1), len(keys) - 1)
        a = b - 1
        w = (n - keys[a]) / (keys[b] - keys[a])
        va = seq.data[index[int(keys[a])]].astype(np.float32)
        vb = seq.data[index[int(keys[b])]].astype(np.float32)
        out.append(mse(seq.data[i].astype(np.float32), (1 - w) * va + w * vb))
    return out


def per_frame_assets(seq, total_bytes: int, seconds: float, seed: int) -> tuple[list[float], int, float]:
    """Per-frame MSE, bytes and training seconds of one independent asset per frame."""
    share = total_bytes // len(seq.frames)
    errors, used, t0 = [], 0, time.perf_counter()
    for i, (n, path) in enumerate(zip(seq.frames, seq.paths)):
        vol = read_volume(path)  # the frame's own active box, as compressing the file would see it
        settings = CompressSettings(max_bytes=share, network=PER_FRAME_NETWORK,
                                    time_limit=seconds / len(seq.frames), seed=seed)
        try:
            r = compress(vol, settings)
        except NeuvolError as e:
            sys.exit(f"per-frame baseline cannot meet {share} bytes per frame: {e}")
        used += len(r.asset_bytes)
        placed = place_in_box(type(vol)(decode(r.asset), vol.index_to_world, vol.source), seq.dims, seq.index_to_world)
        errors.append(mse(seq.data[i].astype(np.float32), placed.data))
        print(f"  per-frame asset {n}: {len(r.asset_bytes)} bytes, {r.psnr_db:.2f} dB on its own box", file=sys.stderr)
    return errors, used, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pattern", default=str(DEFAULT_PATTERN))
    ap.add_argument("--ratio", type=float, default=200.0)
    ap.add_argument("--keyframe-every", type=int, default=10)
    ap.add_argument("--train-every", type=int, default=2)
    ap.add_argument("--time-limit", type=float, default=300.0, help="seconds for the sequence asset and, in total, for the per-frame assets")
    ap.add_argument("--time-encoding", choices=("latent", "direct"), default="direct")
    ap.add_argument("--sampling", choices=("uniform", "density", "adaptive"), default="uniform")
    ap.add_argument("--loss", choices=("l1", "l2"), default="l1")
    ap.add_argument("--frames", help="a subset of frames (A-B[:STEP]) for a quick check")
    ap.add_argument("--no-per-frame", action="store_true", help="skip the per-frame assets (half the run time)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "temporal"))
    args = ap.parse_args()

    seq = read_sequence(args.pattern, frames=parse_frames(args.frames) if args.frames else None)
    lo, hi = seq.value_range()
    rng = hi - lo
    budget = int(seq.nbytes / args.ratio)
    dense = seq.data[0].nbytes * len(seq.frames)
    print(f"{seq.source}: {len(seq.frames)} frames, box {'x'.join(map(str, seq.dims))}, {seq.nbytes} source voxel "
          f"bytes ({dense} as dense boxes), budget {budget} bytes (1:{args.ratio:g})", file=sys.stderr)

    settings = CompressSettings(ratio=args.ratio, time_limit=args.time_limit, seed=args.seed,
                                sampling=args.sampling, loss=args.loss, keyframe_every=args.keyframe_every,
                                train_every=args.train_every,
                                network=NetworkConfig(time_encoding=args.time_encoding))
    last = [0.0]

    def report(p):
        if p.elapsed_s - last[0] >= 30:
            last[0] = p.elapsed_s
            print(f"  epoch {p.epoch}: training PSNR {p.psnr_db:.2f} dB over {p.frames} frames, {p.elapsed_s:.0f} s",
                  file=sys.stderr)

    r = compress_sequence(seq, settings, progress=report)
    keys = r.asset.keyframes
    seen = {f["frame"]: f["trained"] for f in r.frames}
    nn_mse = []
    for i, n in enumerate(seq.frames):
        nn_mse.append(mse(seq.data[i].astype(np.float32), decode(r.asset, time=float(n))))
    lerp_mse = keyframe_lerp(seq, keys)
    lerp_bytes = sum(seq.frame_bytes[seq.frames.index(int(k))] for k in keys)
    methods = {"fv-srn (one asset)": nn_mse, "keyframe lerp": lerp_mse}
    sizes = {"fv-srn (one asset)": len(r.asset_bytes), "keyframe lerp": lerp_bytes}
    seconds = {"fv-srn (one asset)": r.train_seconds, "keyframe lerp": 0.0}
    if not args.no_per_frame:
        name = "per-frame assets"
        methods[name], sizes[name], seconds[name] = per_frame_assets(seq, len(r.asset_bytes), args.time_limit,
                                                                     args.seed)

    unseen = [i for i, n in enumerate(seq.frames) if not seen[n]]
    trained = [i for i, n in enumerate(seq.frames) if seen[n]]

    def sel(v, idx):
        return [v[i] for i in idx]

    lines = [
        f"Source: {seq.nbytes} voxel bytes over all frames' own boxes ({dense} as {len(seq.frames)} dense union boxes); "
        f"budget 1:{args.ratio:g} = {budget} bytes; sampling {args.sampling}.",
        "",
        f"Smoke plume, {len(seq.frames)} frames {seq.frames[0]}-{seq.frames[-1]}, keyframes {', '.join(f'{k:g}' for k in keys)}, "
        f"fv-srn trained on {len(trained)} frames (every {args.train_every} + keyframes), time encoding "
        f"{args.time_encoding}, latent grid {'x'.join(map(str, r.asset.config.latent_res))}x16, "
        f"{r.epochs} epochs ({r.stopped}).",
        "",
        "| method | bytes | ratio | train s | pooled PSNR all | seen | unseen | mean dB unseen |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    summary = {}
    for name, v in methods.items():
        row = {"bytes": sizes[name], "ratio": seq.nbytes / sizes[name], "train_seconds": seconds[name],
               "pooled_psnr_db": pooled(v, rng), "pooled_seen_db": pooled(sel(v, trained), rng),
               "pooled_unseen_db": pooled(sel(v, unseen), rng),
               "mean_unseen_db": float(np.mean([psnr_from_mse(m, rng) for m in sel(v, unseen)]))}
        summary[name] = row
        lines.append(f"| {name} | {row['bytes']} | 1:{row['ratio']:.1f} | {row['train_seconds']:.0f} | "
                     f"{row['pooled_psnr_db']:.2f} | {row['pooled_seen_db']:.2f} | {row['pooled_unseen_db']:.2f} | "
                     f"{row['mean_unseen_db']:.2f} |")
    gain = summary["fv-srn (one asset)"]["pooled_unseen_db"] - summary["keyframe lerp"]["pooled_unseen_db"]
    lines += ["", f"fv-srn minus keyframe lerp on unseen frames (pooled): {gain:+.2f} dB", "",
              "| frame | seen | " + " | ".join(f"{m} dB" for m in methods) + " |",
              "|---:|:---:|" + "---:|" * len(methods)]
    per_frame = []
    for i, n in enumerate(seq.frames):
        vals = [psnr_from_mse(v[i], rng) for v in methods.values()]
        per_frame.append({"frame": n, "seen": seen[n], **{k: vals[j] for j, k in enumerate(methods)}})
        lines.append(f"| {n} | {'x' if seen[n] else ''} | " + " | ".join(f"{x:.2f}" for x in vals) + " |")
    text = "\n".join(lines)
    print(text)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "temporal.json").write_text(json.dumps({"settings": vars(args), "summary": summary, "frames": per_frame,
                                                   "keyframes": keys, "source_bytes": seq.nbytes}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    f = np.array(seq.frames)
    for name, v in methods.items():
        label = name + (" (exact at keyframes)" if name == "keyframe lerp" else "")
        ax.plot(f, [psnr_from_mse(m, rng) for m in v], label=label, marker="." if name.startswith("fv") else None)
    ax.scatter(f[unseen], [psnr_from_mse(nn_mse[i], rng) for i in unseen], facecolors="none", edgecolors="k",
               zorder=3, label="fv-srn, frame not trained")
    for k in keys:
        ax.axvline(k, color="0.85", lw=0.8, zorder=0)
    ax.set_xlabel("source frame")
    ax.set_ylabel("PSNR (dB, sequence data range)")
    ax.set_title(f"smoke plume 1:{args.ratio:g}, keyframe every {args.keyframe_every}, train every {args.train_every}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "temporal.png", dpi=110)
    print(f"\nwrote {out / 'temporal.json'} and {out / 'temporal.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
