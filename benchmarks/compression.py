"""fV-SRN against the baselines at equal compression ratio.

    python benchmarks/compression.py [--volumes engine bonsai ...] [--ratios 30 100 300]
        [--time-limit 300] [--out benchmarks/results/compression/300s] [--baselines-only] [--methods ...]

For every volume and target ratio each method gets the same byte budget, voxel bytes of the
source in its own dtype / ratio, and is scored with the same PSNR (baselines.psnr) on its
reconstruction at voxel centres; fV-SRN is scored on its asset as saved, decoded by the numpy
evaluator. fV-SRN runs as `fv-srn` (the default: rate-trained grids, bits per value chosen by the
rate–distortion search) and, on request, `fv-srn plain` (8-bit grids without a rate term, asset
format 1's method). Prints a markdown table and writes it, the rows as JSON and a plot into --out.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from baselines import BASELINES, BudgetUnreachable, psnr
from neuvol.core.util.atomic import atomic_write, atomic_write_bytes
from neuvol.core.errors import NeuvolError

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / ".." / "shared" / "data" / "volumes"
DEFAULT_VOLUMES = ["engine", "bonsai", "heptane", "mni152_2009", "hydrogen", "cth_pressure"]
FVSRN = "fv-srn"
FVSRN_PLAIN = "fv-srn plain"  # 8-bit min/max grids without a rate term: asset format 1's method
FVSRN_METHODS = {FVSRN: {}, FVSRN_PLAIN: {"latent_bits": "plain"}}


def find_volume(data_dir: Path, name: str) -> Path:
    """The raw file NAME_XxYxZ_DTYPE.raw for a short name such as 'engine'."""
    matches = sorted(p for p in data_dir.glob(f"{name}_*x*x*_*.raw")
                     if p.stem[len(name) + 1:].count("_") == 1)
    if not matches:
        sys.exit(f"error: no volume named {name!r} in {data_dir}")
    return matches[0]


def load_volume(path: Path):
    from neuvol.core.volume.files import read_volume

    return read_volume(str(path))


def run_fvsrn(volume, ratio: float, time_limit: float, options: dict) -> dict:
    """`options`: CompressSettings fields other than the defaults (FVSRN_METHODS)."""
    from neuvol.core.asset.format import load_asset_bytes
    from neuvol.core import CompressSettings, compress
    from neuvol.core.evaluation.evaluator import decode

    start = time.perf_counter()
    result = compress(volume, CompressSettings(ratio=ratio, time_limit=time_limit, seed=0, **options))
    seconds = time.perf_counter() - start
    load_start = time.perf_counter()
    asset = load_asset_bytes(result.asset_bytes)
    load_ms = (time.perf_counter() - load_start) * 1e3
    recon = decode(asset)
    coding = asset.header.get("latent_coding") or {}
    grid = f"{'x'.join(map(str, asset.config.latent_res))}x{asset.config.latent_features}F"
    rated = coding.get("method") == "rate"
    how = f"grid {grid}, {coding['bits_per_value']:.2f} bits/value" if rated else f"grid {grid}, 8-bit"
    return {
        "nbytes": len(result.asset_bytes),
        "psnr_db": psnr(volume.data, recon),
        "seconds": seconds,
        "load_ms": load_ms,
        "detail": f"{how}, {result.epochs} epochs, {result.train_seconds:.0f} s training, load {load_ms:.0f} ms",
        "codec_psnr_db": result.psnr_db,
        "codec_ratio": result.ratio,
        "search": coding.get("search"),
    }


def run_baseline(name: str, data: np.ndarray, target_bytes: int) -> dict:
    start = time.perf_counter()
    result = BASELINES[name].run(data, target_bytes)
    seconds = time.perf_counter() - start
    if result.recon.shape != data.shape or result.nbytes > target_bytes:
        raise AssertionError(f"{name} broke its contract: {result.nbytes} bytes for {target_bytes}")
    return {"nbytes": result.nbytes, "psnr_db": psnr(data, result.recon), "seconds": seconds,
            "detail": result.detail}


def markdown_table(rows: list[dict]) -> str:
    lines = ["| volume | target ratio | method | ratio | PSNR dB | seconds | detail |",
             "|---|---:|---|---:|---:|---:|---|"]
    for r in rows:
        if r.get("nbytes") is None:
            lines.append(f"| {r['volume']} | 1:{r['target_ratio']:g} | {r['method']} | – | – | – | {r['detail']} |")
        else:
            lines.append(f"| {r['volume']} | 1:{r['target_ratio']:g} | {r['method']} | 1:{r['ratio']:.1f} "
                         f"| {r['psnr_db']:.2f} | {r['seconds']:.1f} | {r['detail']} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    volumes = list(dict.fromkeys(r["volume"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    cols = min(3, len(volumes))
    nrows = math.ceil(len(volumes) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5 * cols, 4 * nrows), squeeze=False)
    for ax, vol in zip(axes.flat, volumes):
        for method in methods:
            pts = sorted((r["ratio"], r["psnr_db"]) for r in rows
                         if r["volume"] == vol and r["method"] == method and r.get("nbytes") is not None)
            if pts:
                ax.plot(*zip(*pts), marker="o", label=method)
        ax.set_xscale("log")
        # Ticks at the target ratios: achieved ratios sit within a few % of them, where the
        # default log ticks would be unreadable.
        ratios = [r["ratio"] for r in rows if r["volume"] == vol and r.get("nbytes") is not None]
        if ratios:
            ax.set_xlim(min(ratios) / 1.3, max(ratios) * 1.3)
        ax.set_xticks(sorted({r["target_ratio"] for r in rows if r["volume"] == vol}))
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(vol)
        ax.set_xlabel("compression ratio (1:x)")
        ax.set_ylabel("PSNR [dB]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(volumes):]:
        ax.set_visible(False)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--volumes", nargs="+", default=DEFAULT_VOLUMES)
    parser.add_argument("--ratios", nargs="+", type=float, default=[30.0, 100.0, 300.0])
    parser.add_argument("--time-limit", type=float, default=300.0, help="seconds per fV-SRN run")
    parser.add_argument("--out", type=Path, help="default: benchmarks/results/compression/<time limit>s")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--baselines-only", action="store_true", help="skip fV-SRN")
    parser.add_argument("--methods", nargs="+", choices=[*FVSRN_METHODS, *BASELINES],
                        help="subset of methods (default: all)")
    parser.add_argument("--previous", type=Path,
                        help="results.json of an earlier run: its rows are kept and not run again")
    args = parser.parse_args(argv)
    args.out = args.out or REPO / "benchmarks" / "results" / "compression" / f"{args.time_limit:g}s"

    methods = args.methods or [FVSRN, *BASELINES]
    if args.baselines_only:
        methods = [m for m in methods if m not in FVSRN_METHODS]
    args.out.mkdir(parents=True, exist_ok=True)

    rows: list[dict] = json.loads(args.previous.read_text()) if args.previous else []
    done = {(r["volume"], r["target_ratio"], r["method"]) for r in rows}
    for name in args.volumes:
        volume = load_volume(find_volume(args.data, name))
        data = volume.data
        for ratio in args.ratios:
            target = int(volume.nbytes // ratio)
            for method in methods:
                row = {"volume": name, "shape_zyx": list(data.shape), "dtype": str(data.dtype),
                       "source_bytes": int(volume.nbytes), "target_ratio": ratio,
                       "target_bytes": target, "method": method}
                if method not in FVSRN_METHODS and ratio > BASELINES[method].max_ratio or (name, ratio, method) in done:
                    continue
                try:
                    if method in FVSRN_METHODS:
                        row.update(run_fvsrn(volume, ratio, args.time_limit, FVSRN_METHODS[method]))
                    else:
                        row.update(run_baseline(method, data, target))
                    row["ratio"] = volume.nbytes / row["nbytes"]
                except (BudgetUnreachable, NeuvolError) as exc:
                    row.update(nbytes=None, detail=f"unreachable: {exc}")
                rows.append(row)
                print(markdown_table([row]).splitlines()[-1], flush=True)
                # after every run, so an interrupted benchmark keeps what it measured
                atomic_write_bytes(args.out / "results.json", (json.dumps(rows, indent=1) + "\n").encode())

    table = markdown_table(rows)
    print()
    print(table, end="")
    atomic_write_bytes(args.out / "results.md", table.encode())
    plot(rows, args.out / "results.png")
    print(f"\nwrote {args.out / 'results.md'}, results.json, results.png")


if __name__ == "__main__":
    main()
