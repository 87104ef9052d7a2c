"""Frame time of the CPU renderer: 512x512 DVR of a 256^3 volume at step 0.5, with and without
empty-space skipping (issue 3's target: <= 3 s per frame on 2 cores for the asset).

    .venv/bin/python benchmarks/render.py                       # reference grid (bonsai)
    .venv/bin/python benchmarks/render.py --asset bonsai.nvol   # the compressed asset
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent))

from neuvol.core.camera import Camera  # noqa: E402
from neuvol.core.cli_render import box_centre_and_radius  # noqa: E402
from neuvol.core.field import GridField  # noqa: E402
from neuvol.core.render import RenderSettings, render  # noqa: E402
from neuvol.core.transfer import resolve_tf  # noqa: E402
from neuvol.core.volume import Volume  # noqa: E402

BONSAI = ROOT / "../shared/data/volumes/bonsai_256x256x256_uint8.raw"


def load(asset: str | None):
    if asset:
        from neuvol.core.asset import load_asset
        from neuvol.core.evaluator import AssetField

        a = load_asset(asset)
        return f"asset {Path(asset).name}", AssetField(a), a.normalised_to_world()
    data = np.fromfile(BONSAI, dtype=np.uint8).reshape(256, 256, 256)
    volume = Volume(data, source=str(BONSAI))
    return "grid bonsai 256^3", GridField.from_volume(volume), volume.normalised_to_world()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--asset", help=".nvol to render instead of the bonsai grid")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tf", default="bone")
    ap.add_argument("--step", type=float, default=0.5)
    ap.add_argument("--repeat", type=int, default=1, help="frames per configuration (best is reported)")
    args = ap.parse_args()

    name, field, box = load(args.asset)
    centre, radius = box_centre_and_radius(box)
    camera = Camera.orbit(30, 20, 2.2 * radius, 40, args.size, args.size, target=centre)
    tf = resolve_tf(args.tf)
    print(f"{name}, {args.size}x{args.size}, step {args.step}, TF {args.tf}, {args.threads} threads")
    print(f"{'skipping':>9} {'s/frame':>8} {'samples':>12} {'Msamples/s':>11} {'coverage':>9}")
    images = {}
    for skip in (False, True):
        best = None
        for _ in range(args.repeat):
            s = RenderSettings(step=args.step, threads=args.threads, empty_space_skipping=skip)
            r = render(field, camera, tf, s, box)
            best = r if best is None or r.seconds < best.seconds else best
        images[skip] = best.rgba
        print(f"{'on' if skip else 'off':>9} {best.seconds:8.2f} {best.samples:12d} "
              f"{best.samples / best.seconds / 1e6:11.2f} {(best.rgba[..., 3] > 0).mean():9.3f}")
    print(f"max |skip on - skip off| = {np.abs(images[True] - images[False]).max():.2e}")


if __name__ == "__main__":
    main()
