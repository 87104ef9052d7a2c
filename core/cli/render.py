"""`neuvol render` and `neuvol compare-render`: the renderer from the command line.

INPUT is a compressed asset (.nvol) or any volume the readers understand, so the same command
gives the asset render and the reference render of the original grid, with identical cameras.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from ..asset.format import load_asset
from ..backends import AssetRenderer, device_help, devices
from ..errors import NeuvolError
from ..render.camera import Camera
from ..render.cpu_renderer import MODES, RenderSettings, render
from ..render.field import GRADIENT_METHODS, GridField
from ..render.image_files import image_problem, save_image
from ..render.image_metrics import psnr, ssim
from ..render.transfer import presets, resolve_tf
from ..util.choices import help_text, values
from ..volume.files import read_volume
from .frames import frame_outputs, frames_summary, is_frame_pattern, run_frames


def load_field(path: str, time: float | None = None):
    """(Field, normalised->world matrix) of an asset or a volume file."""
    p = Path(path)
    if not p.exists():
        raise NeuvolError(f"{path}: no such file")
    if p.suffix.lower() == ".nvol":
        from ..evaluation.evaluator import AssetField  # numba: loaded when an asset is rendered

        asset = load_asset(p)
        if time is not None:
            keys = asset.keyframes
            if len(keys) == 1:
                raise NeuvolError(f"{path}: --time applies to sequence assets; this asset holds a single volume")
            if not keys[0] <= time <= keys[-1]:
                raise NeuvolError(f"{path}: --time {time:g} lies outside the asset's frames {keys[0]:g}-{keys[-1]:g}")
        return AssetField(asset, time), asset.normalised_to_world()
    if time is not None:
        raise NeuvolError(f"{path}: --time applies to sequence assets (.nvol), not to a volume file")
    volume = read_volume(p)
    return GridField.from_volume(volume), volume.normalised_to_world()


def box_centre_and_radius(box_to_world: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the box and the radius of a sphere around it (the longest half-diagonal)."""
    corners = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)]) @ box_to_world.T
    centre = box_to_world @ np.array([0.5, 0.5, 0.5, 1.0])
    return centre[:3], float(np.linalg.norm(corners[:, :3] - centre[:3], axis=1).max())


def orbit_camera(args, box_to_world: np.ndarray, yaw: float) -> Camera:
    centre, radius = box_centre_and_radius(box_to_world)
    # default: the bounding sphere just fits the field of view
    distance = args.distance if args.distance is not None else 1.05 * radius / math.sin(math.radians(args.fov) / 2)
    if distance <= radius and args.distance is None:
        distance = 2 * radius
    return Camera.orbit(yaw, args.pitch, distance, args.fov, args.width, args.height, target=centre,
                        far=distance + 2 * radius, orthographic=args.ortho)


def camera_from_file(path: str, width: int, height: int) -> Camera:
    """A JSON file {"view_matrix": 4x4, "projection_matrix": 4x4}, rows as mathutils prints them."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        view, proj = np.array(d["view_matrix"], dtype=float), np.array(d["projection_matrix"], dtype=float)
    except OSError as e:
        raise NeuvolError(f"{path}: cannot read camera ({e.strerror})") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise NeuvolError(f"{path}: camera file needs view_matrix and projection_matrix as 4x4 lists") from None
    if view.shape != (4, 4) or proj.shape != (4, 4):
        raise NeuvolError(f"{path}: view_matrix and projection_matrix must be 4x4")
    return Camera(view, proj, width, height)


def settings_from(args) -> RenderSettings:
    return RenderSettings(mode=args.mode, step=args.step, opacity_scale=args.opacity_scale,
                          iso_value=args.iso, shading=args.shading or args.mode == "iso",
                          gradient_method=args.gradient, empty_space_skipping=not args.no_skip,
                          threads=args.threads)


def _add_render_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--height", type=int, default=512)
    p.add_argument("--pitch", type=float, default=20.0, help="orbit elevation in degrees")
    p.add_argument("--distance", type=float, default=None,
                   help="orbit distance in world units (default: the volume's bounding sphere fills the view)")
    p.add_argument("--fov", type=float, default=40.0, help="field of view across the larger side, degrees")
    p.add_argument("--ortho", action="store_true", help="orthographic instead of perspective")
    p.add_argument("--tf", default="grayscale", help=f"transfer function: a preset ({', '.join(presets())}) or a JSON file")
    p.add_argument("--opacity-scale", type=float, default=1.0)
    p.add_argument("--mode", choices=values(MODES), default="dvr", help=help_text(MODES))
    p.add_argument("--iso", type=float, default=0.5, help="iso value in normalised density (iso mode)")
    p.add_argument("--step", type=float, default=0.5, help="step size in voxels")
    p.add_argument("--shading", action="store_true", help="Blinn-Phong shading in DVR (always on for iso)")
    p.add_argument("--gradient", choices=GRADIENT_METHODS, default="fd")
    p.add_argument("--no-skip", action="store_true", help="disable empty-space skipping")
    p.add_argument("--threads", type=int, default=0, help="0: one per core")
    p.add_argument("--time", type=float, default=None, help="time of a sequence asset in its source frame numbers (23.5: halfway from frame 23 to 24)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def add_commands(subparsers) -> None:
    """Register `render` and `compare-render` on an argparse subparsers object."""
    p = subparsers.add_parser("render", help="render an asset or a volume to EXR or PNG")
    p.add_argument("input", help="asset (.nvol) or volume file")
    p.add_argument("-o", "--output", required=True, help="image to write (.exr with depth, or .png)")
    p.add_argument("--camera", default="orbit", help="'orbit' or a JSON file with view/projection matrices")
    p.add_argument("--yaw", type=float, default=30.0, help="orbit azimuth in degrees")
    p.add_argument("--device", choices=devices(), default="auto", help=device_help())
    p.add_argument("--frames", metavar="A-B[:STEP]",
                   help="sequence assets: render each frame (0-199, 0-58:2, 3,5,7-9) to an output pattern "
                        "like out_####.exr (a pattern alone: every source frame); frames already written "
                        "whole are skipped")
    p.add_argument("--overwrite", action="store_true",
                   help="with a frame pattern: render every frame, even those already done")
    _add_render_options(p)
    p.set_defaults(func=cmd_render)

    p = subparsers.add_parser("compare-render", help="PSNR/SSIM between renders of an asset and its source")
    p.add_argument("asset", help="compressed asset (.nvol)")
    p.add_argument("volume", help="the original volume")
    p.add_argument("--views", type=int, default=8, help="orbit views evenly spaced in yaw")
    _add_render_options(p)
    p.set_defaults(func=cmd_compare_render, width=256, height=256)


def renderer_for(field, device: str):
    """(render function, backend name) for a loaded INPUT: core/backends.AssetRenderer for an
    asset (a GPU backend's fused marcher, or the CPU with a one-line notice why), the CPU
    renderer for a plain volume."""
    if isinstance(field, GridField):
        return render, "cpu"
    r = AssetRenderer(field.asset, device, notify=lambda m: print(f"neuvol: {m}", file=sys.stderr))
    if r.gpu is None:
        return render, "cpu"
    return (lambda field, camera, tf, settings, box: r.render(camera, tf, settings, box, field.time)), r.backend


def _check_size(args) -> None:
    if args.width < 1 or args.height < 1:
        raise NeuvolError(f"image size must be at least 1x1, got {args.width}x{args.height}")


def _camera(args, box: np.ndarray) -> Camera:
    if args.camera == "orbit":
        return orbit_camera(args, box, args.yaw)
    return camera_from_file(args.camera, args.width, args.height)


def cmd_render(args) -> int:
    _check_size(args)
    out = Path(args.output)
    if out.suffix.lower() not in (".exr", ".png"):
        raise NeuvolError(f"{out}: output must end in .exr or .png")
    if args.frames is not None or is_frame_pattern(out):
        return _render_frames(args, out)
    tf = resolve_tf(args.tf)
    field, box = load_field(args.input, args.time)
    camera = _camera(args, box)
    draw, backend = renderer_for(field, args.device)
    result = draw(field, camera, tf, settings_from(args), box)
    save_image(out, result.rgba, result.depth)
    report = {"output": str(out), "backend": backend, "width": camera.width, "height": camera.height,
              "seconds": round(result.seconds, 4), "samples": result.samples,
              "samples_per_second": result.samples / result.seconds if result.seconds > 0 else 0.0,
              "coverage": float((result.rgba[..., 3] > 0).mean())}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{out}: {camera.width}x{camera.height} in {result.seconds:.2f} s "
              f"({report['samples_per_second'] / 1e6:.2f} M samples/s)")
    return 0


def _render_frames(args, out: Path) -> int:
    """One image per source frame (time = the frame number, as --time), each on its own and
    resumable (core/cli/frames.run_frames): the asset, camera and renderer are set up once, and only the
    field's time changes from frame to frame."""

    what = "--frames" if args.frames is not None else "a frame pattern"
    if args.time is not None:
        raise NeuvolError("give either --time or --frames, not both" if args.frames is not None else
                          f"{out}: --time renders one image; give a file name without a frame slot")
    if Path(args.input).suffix.lower() != ".nvol":
        raise NeuvolError(f"{args.input}: {what} needs a sequence asset (.nvol), not a volume file")
    tf = resolve_tf(args.tf)
    field, box = load_field(args.input)
    outputs = frame_outputs(field.asset, args.input, out, args.frames)
    if not outputs[0][0].parent.is_dir():
        raise NeuvolError(f"{out}: directory {outputs[0][0].parent} does not exist")
    camera = _camera(args, box)
    settings = settings_from(args)
    draw, backend = renderer_for(field, args.device)

    def make(path: Path, time: float) -> None:
        field.time = time
        result = draw(field, camera, tf, settings, box)
        save_image(path, result.rgba, result.depth)

    done = run_frames(args, outputs, lambda p: image_problem(p, camera.width, camera.height), make, "rendered")
    record = {"output": str(out), "backend": backend, "width": camera.width, "height": camera.height, **done}
    if args.json:
        print(json.dumps(record))
    else:
        print(frames_summary(out, done, "rendered") + f", {camera.width}x{camera.height}")
    return 0


def cmd_compare_render(args) -> int:
    _check_size(args)
    if args.views < 1:
        raise NeuvolError(f"--views must be at least 1, got {args.views}")
    tf = resolve_tf(args.tf)
    asset_field, asset_box = load_field(args.asset, args.time)
    ref_field, ref_box = load_field(args.volume)
    settings = settings_from(args)
    views = []
    for i in range(args.views):
        yaw = 360.0 * i / args.views
        camera = orbit_camera(args, ref_box, yaw)  # both through the reference's camera
        ref = render(ref_field, camera, tf, settings, ref_box)
        test = render(asset_field, camera, tf, settings, asset_box)
        views.append({"yaw": yaw, "psnr": psnr(ref.rgba, test.rgba), "ssim": ssim(ref.rgba, test.rgba),
                      "seconds_asset": round(test.seconds, 4), "seconds_reference": round(ref.seconds, 4)})
    summary = {"asset": args.asset, "volume": args.volume, "views": views,
               "mean_psnr": float(np.mean([v["psnr"] for v in views])),
               "mean_ssim": float(np.mean([v["ssim"] for v in views])),
               "min_ssim": float(min(v["ssim"] for v in views))}
    if args.json:
        print(json.dumps(summary))
    else:
        for v in views:
            print(f"yaw {v['yaw']:6.1f}: PSNR {v['psnr']:6.2f} dB  SSIM {v['ssim']:.4f}")
        print(f"mean: PSNR {summary['mean_psnr']:.2f} dB  SSIM {summary['mean_ssim']:.4f}")
    return 0
