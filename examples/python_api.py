"""neuvol from Python, for scripts and notebooks: a time-varying smoke cache in one asset, sampled
and rendered at a time between two source frames.

    python examples/python_api.py [--pattern smoke_####_64x96x64.vdb] [--frames 20-29] [--time-limit 60 | --epochs N] [--out DIR]

read a VDB sequence -> compress it into one asset (training needs torch) -> save it -> per-frame
PSNR -> decode frame 23.5 (between two source frames) to a VDB -> point-sample it -> render it
to a PNG. Decoding and rendering use the GPU kernels when one is usable (core/backends), else
the CPU, and need numpy + numba only.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from neuvol.core import CompressSettings, NeuvolError, compress_sequence, load_asset, read_sequence, save_asset
from neuvol.core.backends import AssetRenderer, PointSampler
from neuvol.core.render.camera import Camera
from neuvol.core.cli.render import box_centre_and_radius
from neuvol.core.evaluation.to_files import write_decoded
from neuvol.core.render.image_files import save_image
from neuvol.core.volume.sequence import parse_frames
from neuvol.core.render.transfer import resolve_tf

ROOT = Path(__file__).resolve().parent.parent
PLUME = ROOT.parent / "shared/data/sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pattern", default=str(PLUME))
    ap.add_argument("--frames", default="20-29")
    ap.add_argument("--time-limit", type=float, default=60.0, help="seconds of training")
    ap.add_argument("--epochs", type=int, help="train this many epochs instead (the same asset on any machine)")
    ap.add_argument("--time", type=float, default=23.5, help="the time to decode and render, in source frames")
    ap.add_argument("--out", default="out/python_api")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    seq = read_sequence(args.pattern, frames=parse_frames(args.frames))
    print(f"{len(seq.frames)} frames in a {'x'.join(map(str, seq.dims))} box, {seq.nbytes / 1e6:.1f} MB of voxels")
    settings = CompressSettings(ratio=100, time_limit=None if args.epochs else args.time_limit, epochs=args.epochs,
                                keyframe_every=5)
    result = compress_sequence(seq, settings,
                               progress=lambda p: print(f"  epoch {p.epoch}: {p.psnr_db:.2f} dB", end="\r"))
    path = out / "plume.nvol"
    save_asset(result.asset, path)
    print(f"\n{path}: 1:{result.ratio:.0f}, pooled PSNR {result.psnr_db:.2f} dB, {result.epochs} epochs")
    for f in result.frames:
        print(f"  frame {f['frame']}: {f['psnr_db']:.2f} dB{'' if f['trained'] else ' (not trained)'}")

    asset = load_asset(path)  # from here on, no torch
    notice = lambda message: print(f"  note: {message}")  # noqa: E731 - why the CPU was used, if it was
    sampler = PointSampler(asset, "auto", notice)
    write_decoded(asset, [(out / "frame.vdb", args.time)], sampler=sampler)
    u = np.random.default_rng(0).random((5, 3), dtype=np.float32)  # normalised box positions
    print(f"{out / 'frame.vdb'} written at time {args.time}; density at 5 points: {np.round(sampler.sample(u, args.time), 3)}")

    box = asset.normalised_to_world()
    centre, radius = box_centre_and_radius(box)
    distance = 1.05 * radius / math.sin(math.radians(40.0) / 2)  # the bounding sphere fills the 40° view
    camera = Camera.orbit(30.0, 20.0, distance, 40.0, 384, 384, target=centre)
    image = AssetRenderer(asset, "auto", notice).render(camera, resolve_tf("fire"), None, box, args.time)
    save_image(out / "frame.png", image.rgba, image.depth)
    print(f"{out / 'frame.png'}: rendered in {image.seconds:.2f} s")


if __name__ == "__main__":
    try:
        main()
    except NeuvolError as e:  # a user mistake (a missing frame, a budget too small): one line, no traceback
        sys.exit(f"python_api.py: {e}")
