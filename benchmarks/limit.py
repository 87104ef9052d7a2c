"""Where one volume's quality stops: the grid's bits, its bytes, the network, or the training time.

    python benchmarks/limit.py [--volume heptane] [--ratio 100] [--time-limit 300]
        [--runs NAME ...] [--out benchmarks/results/limit/VOLUME_RATIO]

When fV-SRN misses a target at a ratio (heptane: 36 dB at 1:100 where 40 was asked), the
rate–distortion search has only chosen among grid bit depths and feature counts. This runs the
same volume with one thing changed at a time, each scored as benchmarks/compression.py scores
fV-SRN (its asset as saved, decoded, PSNR at every voxel):

- every fixed bit depth at the ratio: how much the search's choice costs, if anything;
- a ten times larger byte budget (plain 8-bit grid, the search's choice there; coded, its file
  comes out smaller than that): whether the grid's size is the limit;
- a twice as wide network (3x64), at the ratio (3 bits, and with the search) and at the larger
  budget: whether the network is;
- three times the training time, at the ratio (with the search) and at the larger budget.

Runs one after another (each needs the whole CPU); the rows are written after every run, so
`--runs` can resume an interrupted one. Prints a markdown table and writes it into --out.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from compression import DEFAULT_DATA, REPO, find_volume, load_volume, run_fvsrn
from neuvol.core.util.atomic import atomic_write_bytes
from neuvol.core.model.config import NetworkConfig


@dataclass(frozen=True)
class Run:
    """One configuration: the byte budget and time as multiples of the benchmark's, and
    CompressSettings fields."""

    name: str
    what: str
    bytes_x: float = 1.0
    time_x: float = 1.0
    options: dict = field(default_factory=dict)


WIDE = NetworkConfig(channels=64)
RUNS = [
    Run("search", "the search (default)"),
    *(Run(f"bits {b:g}", f"{b:g} bit{'s' * (b != 1)} per latent value", options={"latent_bits": b}) for b in (1.0, 1.5, 2.0, 3.0)),
    Run("10x bytes", "a 10x byte budget, plain grid", bytes_x=10, options={"latent_bits": "plain"}),
    Run("3x64", "network 3x64, 3 bits", options={"latent_bits": 3.0, "network": WIDE}),
    Run("3x64 search", "network 3x64, the search", options={"network": WIDE}),
    Run("3x64 10x bytes", "network 3x64, a 10x byte budget, plain grid", bytes_x=10,
        options={"latent_bits": "plain", "network": WIDE}),
    Run("3x time", "three times the training time, the search", time_x=3),
    Run("3x time 10x bytes", "three times the time, a 10x byte budget, plain grid", bytes_x=10, time_x=3,
        options={"latent_bits": "plain"}),
]


def markdown_table(rows: list[dict], volume: str, ratio: float, time_limit: float) -> str:
    lines = [f"{volume}, fV-SRN at 1:{ratio:g} with {time_limit:g} s unless the row says otherwise",
             "", "| run | ratio | seconds | PSNR dB | detail |", "|---|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['what']} | 1:{r['ratio']:.1f} | {r['time_limit']:g} | {r['psnr_db']:.2f} | {r['detail']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--volume", default="heptane")
    parser.add_argument("--ratio", type=float, default=100.0)
    parser.add_argument("--time-limit", type=float, default=300.0)
    parser.add_argument("--runs", nargs="+", choices=[r.name for r in RUNS], help="subset (default: all)")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, help="default: benchmarks/results/limit/VOLUME_RATIO")
    args = parser.parse_args(argv)
    args.out = args.out or REPO / "benchmarks" / "results" / "limit" / f"{args.volume}_{args.ratio:g}"

    args.out.mkdir(parents=True, exist_ok=True)
    results = args.out / "results.json"
    rows: list[dict] = json.loads(results.read_text()) if results.exists() else []
    if any((r["volume"], r["base_ratio"]) != (args.volume, args.ratio) for r in rows):
        parser.error(f"{results} holds another volume or ratio: give another --out")
    volume = load_volume(find_volume(args.data, args.volume))
    for run in RUNS:
        if args.runs and run.name not in args.runs:
            continue
        ratio, time_limit = args.ratio / run.bytes_x, args.time_limit * run.time_x
        row = {"volume": args.volume, "base_ratio": args.ratio, "run": run.name, "what": run.what,
               "target_ratio": ratio, "time_limit": time_limit}
        row.update(run_fvsrn(volume, ratio, time_limit, run.options))
        row["ratio"] = volume.nbytes / row["nbytes"]
        rows = [r for r in rows if r["run"] != run.name] + [row]
        rows.sort(key=lambda r: [x.name for x in RUNS].index(r["run"]))
        print(markdown_table([row], args.volume, args.ratio, args.time_limit).splitlines()[-1], flush=True)
        atomic_write_bytes(results, (json.dumps(rows, indent=1) + "\n").encode())

    table = markdown_table(rows, args.volume, args.ratio, args.time_limit)
    print()
    print(table, end="")
    atomic_write_bytes(args.out / "results.md", table.encode())


if __name__ == "__main__":
    main()
