"""Frame time of the CPU renderer: 512x512 DVR of a 256^3 volume at step 0.5, with and without
empty-space skipping (target: <= 3 s per frame on 2 cores for the bonsai 1:100 asset). For an
asset, the same frames are also rendered with PyTorch fp32 evaluating the same weights (the
ratio is what to read), and the evaluator's share of the machine's FMA peak is printed.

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

from neuvol.core.render.camera import Camera  # noqa: E402
from neuvol.core.cli.render import box_centre_and_radius  # noqa: E402
from neuvol.core.render.field import GridField  # noqa: E402
from neuvol.core.render.cpu_renderer import RenderSettings, render  # noqa: E402
from neuvol.core.render.transfer import resolve_tf  # noqa: E402
from neuvol.core.volume.volume import Volume  # noqa: E402

BONSAI = ROOT / "../shared/data/volumes/bonsai_256x256x256_uint8.raw"


def load(asset: str | None):
    if asset:
        from neuvol.core.asset.format import load_asset
        from neuvol.core.evaluation.evaluator import AssetField

        a = load_asset(asset)
        return f"asset {Path(asset).name}", AssetField(a), a.normalised_to_world()
    data = np.fromfile(BONSAI, dtype=np.uint8).reshape(256, 256, 256)
    volume = Volume(data, source=str(BONSAI))
    return "grid bonsai 256^3", GridField.from_volume(volume), volume.normalised_to_world()


class TorchField:
    """The asset's network in PyTorch fp32 behind the renderer's Field protocol."""

    def __init__(self, field):
        import torch
        from evaluator import torch_model

        self.torch, self.dims, self.bricks = torch, field.dims, field.bricks
        self.model = torch_model(field.asset)

    def sample(self, u):
        with self.torch.no_grad():
            return self.model(self.torch.from_numpy(np.ascontiguousarray(u))).clamp_(0, 1).reshape(-1).numpy()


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
    if not args.asset:
        return
    import torch
    from fma_peak import fma_peak_flops

    torch.set_num_threads(1)  # one per tile thread
    s = RenderSettings(step=args.step, threads=args.threads)
    ours = min((render(field, camera, tf, s, box) for _ in range(args.repeat)), key=lambda r: r.seconds)
    ref = render(TorchField(field), camera, tf, s, box)
    flops = 2 * sum(o * i for o, i in field.asset.config.layer_shapes())
    peak = fma_peak_flops(args.threads)
    print(f"skipping on: neuvol {ours.seconds:.2f} s, PyTorch fp32 field {ref.seconds:.2f} s "
          f"({ref.seconds / ours.seconds:.1f}x), max |difference| {np.abs(ours.rgba - ref.rgba).max():.1e}; "
          f"{ours.samples / ours.seconds / 1e6:.2f} M samples/s = {ours.samples * flops / ours.seconds / peak:.0%} "
          f"of the {peak / 1e9:.0f} GFLOP/s FMA peak of {args.threads} threads")


if __name__ == "__main__":
    main()
