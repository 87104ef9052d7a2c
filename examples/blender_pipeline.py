"""The whole neural-volume pipeline in Blender, headless, with the PyPI `bpy` module:

    python examples/blender_pipeline.py [VOLUME.raw] [--out DIR] [--time-limit S] [--ratio R]
                                        [--sequence PATTERN [--frames A-B]]

import a volume -> compress it (training runs in a subprocess) -> save the .blend with the asset
next to it and embedded -> render the neural volume from a camera to an Image and an EXR ->
decode it to a native Volume object -> render that with Cycles. With --sequence, a VDB sequence
(e.g. smoke_plume/vdb/smoke_####_64x96x64.vdb) also goes import -> compress -> decode to a
native Volume sequence that plays in step with the neural object.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "examples" / "data" / "neghip_66x66x66_uint8.raw"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("volume", nargs="?", default=str(DEFAULT))
    parser.add_argument("--out", default="out/blender_pipeline")
    parser.add_argument("--time-limit", type=float, default=20.0)
    parser.add_argument("--ratio", type=float, default=10.0)
    parser.add_argument("--sequence", help="also a VDB frame pattern, e.g. smoke_####_64x96x64.vdb")
    parser.add_argument("--frames", default="", help="source frames of --sequence, e.g. 0-9 (default: all)")
    args = parser.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    # Keep Blender's user folders (extension caches) out of the real home directory.
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="neuvol-blender-"))

    import bpy
    from mathutils import Vector

    import neuvol

    neuvol.register()
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "pipeline.blend"))

    bpy.ops.neuvol.import_volume(filepath=args.volume, size=2.0)
    obj = bpy.context.active_object
    print(f"imported {obj.name}: {tuple(obj.neuvol.source_dims)} {obj.neuvol.source_dtype}")

    obj.neuvol.embed = True
    bpy.ops.neuvol.compress(ratio=args.ratio, time_limit=args.time_limit)
    s = obj.neuvol
    print(f"compressed: ratio {s.achieved_ratio:.1f}, {s.asset_bytes} bytes, {s.psnr_db:.2f} dB "
          f"in {s.train_seconds:.0f} s -> {s.asset_path} (embedded too)")
    bpy.ops.wm.save_mainfile()

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.location = (3.5, -3.5, 2.5)
    cam.rotation_euler = (Vector((0, 0, 0)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = 160, 120
    s.density_scale = 2.0
    bpy.ops.neuvol.render(filepath=str(out / "neural.exr"))
    print(f"neural render: image '{bpy.data.images['Neural Volume Render'].name}', {out / 'neural.exr'}")

    bpy.ops.neuvol.decode_to_volume()
    print(f"decoded to native Volume object {s.decoded.name}: {s.decoded.data.filepath}")
    s.final_render = "native"  # renders show the decoded volume, lit by Cycles, not the neural one
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 5.0
    sun.rotation_euler = (0.6, 0.2, 0.8)
    scene.collection.objects.link(sun)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 8
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(out / "cycles.png")
    bpy.ops.render.render(write_still=True)
    bpy.ops.wm.save_mainfile()
    print(f"cycles render of the decoded volume: {out / 'cycles.png'}; scene: {out / 'pipeline.blend'}")
    if args.sequence:
        sequence_step(bpy, str(Path(args.sequence).resolve()), args.frames, args.ratio, args.time_limit)
        bpy.ops.wm.save_mainfile()
    neuvol.unregister()
    return 0


def sequence_step(bpy, pattern: str, frames: str, ratio: float, time_limit: float) -> None:
    """A VDB sequence -> one neural object (all frames in one asset) -> a native Volume sequence."""
    bpy.ops.neuvol.import_volume(filepath=pattern, frames=frames)
    obj = bpy.context.active_object
    s = obj.neuvol
    print(f"imported sequence {obj.name}: {s.source_frame_count} frames ({s.source_frames}), "
          f"{s.original_bytes / 1024:.0f} KiB; scene frame 1 shows frame {1 + obj['neuvol_frame_offset']:g}")
    bpy.ops.neuvol.compress(ratio=ratio, time_limit=time_limit)
    print(f"compressed: {s.status}")
    bpy.ops.neuvol.decode_to_volume()
    v = s.decoded.data
    print(f"decoded to the native Volume sequence {s.decoded.name}: {v.frame_duration} VDB files from "
          f"{v.filepath}, playing at scene frames {v.frame_start}-{v.frame_start + v.frame_duration - 1}")


if __name__ == "__main__":
    sys.exit(main())
