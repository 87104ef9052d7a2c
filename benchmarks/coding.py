"""Which entropy coder for the asset's latent grids: bytes and decode time, side by side.

    python benchmarks/coding.py [--volume bonsai] [--ratio 100] [--time-limit 30]

Trains the volume twice at the ratio, once with plain 8-bit min/max grids and once with the rate
term (core/train/latent_rate.py, 2 bits per value), then codes each grid with rANS as the asset does
(core/asset/section_coding.py) and with zlib, lzma and zstd, against the grid's order-0 entropy per
channel. Prints a markdown table (bytes, encode and decode ms, best of 5).
"""
from __future__ import annotations

import argparse
import lzma
import sys
import time
import zlib
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parent))
from compression import DEFAULT_DATA, find_volume, load_volume  # noqa: E402


def best_of(f, *args, n=5):
    best, out = float("inf"), None
    for _ in range(n):
        t = time.perf_counter()
        out = f(*args)
        best = min(best, time.perf_counter() - t)
    return out, best * 1e3


def coders():
    from neuvol.core.asset import section_coding

    out = [("rANS, per-channel histograms (the asset's)", section_coding.encode,
            lambda b, rows: section_coding.decode(b, *rows.shape))]
    out += [("zlib -9", lambda r: zlib.compress(r.tobytes(), 9), lambda b, _: zlib.decompress(b)),
            ("lzma -9e", lambda r: lzma.compress(r.tobytes(), preset=9 | lzma.PRESET_EXTREME),
             lambda b, _: lzma.decompress(b))]
    try:
        import zstandard
        out.append(("zstd -19", lambda r: zstandard.ZstdCompressor(level=19).compress(r.tobytes()),
                    lambda b, _: zstandard.ZstdDecompressor().decompress(b)))
    except ImportError:
        pass
    return out


def main() -> None:
    from neuvol.core.asset import section_coding
    from neuvol.core import CompressSettings, compress

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volume", default="bonsai")
    ap.add_argument("--ratio", type=float, default=100)
    ap.add_argument("--time-limit", type=float, default=30)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = ap.parse_args()
    vol = load_volume(find_volume(args.data, args.volume))
    print(f"{args.volume} at 1:{args.ratio:g}, {args.time_limit:g} s training each\n")
    print("| grid | coder | bytes | vs order-0 entropy | encode ms | decode ms |")
    print("|---|---|---:|---:|---:|---:|")
    for label, bits in (("8-bit min/max", "plain"), ("rate-trained, 2 bits", 2.0)):
        r = compress(vol, CompressSettings(ratio=args.ratio, time_limit=args.time_limit, seed=0, latent_bits=bits))
        q = r.asset.grids[0].q
        rows = q.reshape(q.shape[0], -1)
        bound = section_coding.entropy_bits(section_coding.row_counts(rows)) / 8
        name = f"{label} {'x'.join(map(str, r.asset.config.latent_res))}x{q.shape[0]} ({r.psnr_db:.2f} dB)"
        print(f"| {name} | raw | {rows.size} | {rows.size / bound:.3f} | | |")
        for cname, enc, dec in coders():
            blob, te = best_of(enc, rows)
            _, td = best_of(dec, blob, rows)
            print(f"| | {cname} | {len(blob)} | {len(blob) / bound:.3f} | {te:.1f} | {td:.1f} |")


if __name__ == "__main__":
    main()
