"""A compressed smoke cache in a shot: a 10-frame animation rendered headless both ways.

    python examples/animation_render.py [--out DIR] [--time-limit S] [--engine CYCLES|EEVEE]

The real smoke plume's frames 20-29 (../shared/data) become one neural sequence asset, placed in
a small scene with a pillar in front of the smoke and a wall behind it, and a camera that
moves. The animation (scene frames 1-10) is rendered twice, the way `blender -b shot.blend -a`
would: with Final Render "Neural" (the asset ray-marched at every frame and composited into the
render by depth) and "Native Volume" (every frame decoded just in time into a VDB that the
render engine lights: shadows on the wall). Frames go to DIR/neural/ and DIR/native/.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PLUME = ROOT.parent / "shared" / "data" / "sequences" / "smoke_plume" / "vdb" / "smoke_####_64x96x64.vdb"


def diffuse(name: str, color):
    from neuvol.addon.compat import node_material

    material = node_material(name)
    nodes = material.node_tree.nodes
    shader = nodes.get("Principled BSDF") or nodes.new("ShaderNodeBsdfPrincipled")
    shader.inputs["Base Color"].default_value = (*color, 1.0)
    return material


def box(bpy, name: str, location, scale, color):
    mesh = bpy.data.meshes.new(name)
    v = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh.from_pydata(v, [], faces)
    mesh.materials.append(diffuse(name, color))
    obj = bpy.data.objects.new(name, mesh)
    obj.location, obj.scale = location, scale
    bpy.context.scene.collection.objects.link(obj)
    return obj


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/animation_render")
    parser.add_argument("--time-limit", type=float, default=30.0, help="training seconds")
    parser.add_argument("--engine", default="CYCLES", choices=("CYCLES", "EEVEE"))
    parser.add_argument("--size", type=int, nargs=2, default=(160, 120))
    args = parser.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="neuvol-blender-"))

    import bpy
    from mathutils import Vector

    import neuvol
    from neuvol.addon.compat import eevee_engine

    neuvol.register()
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "shot.blend"))

    bpy.ops.neuvol.import_volume(filepath=str(PLUME), frames="20-29")
    smoke = bpy.context.active_object
    smoke.scale = smoke.scale / max(smoke.scale)  # the Empty's cube is 2 x scale: 2 units at most
    smoke.location = (0.0, 0.0, smoke.scale.z)  # standing on the floor
    s = smoke.neuvol
    s.density_scale = 0.3
    print(f"imported {smoke.name}: {s.source_frame_count} frames; training {args.time_limit:.0f} s ...")
    s.keyframe_every = 3
    bpy.ops.neuvol.compress(ratio=50, time_limit=args.time_limit)
    print(f"compressed: {s.status}; ratio {s.achieved_ratio:.0f}, {s.psnr_db:.1f} dB")

    box(bpy, "Pillar", (0.35, -1.6, 0.8), (0.15, 0.15, 0.8), (0.8, 0.2, 0.1))   # in front of the smoke
    box(bpy, "Wall", (0.0, 1.6, 1.0), (3.0, 0.05, 2.0), (0.6, 0.6, 0.65))        # behind it
    box(bpy, "Floor", (0.0, 0.0, -0.05), (3.0, 3.0, 0.05), (0.4, 0.4, 0.4))
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.9, 0.3, 0.6)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("Sky")
    world.color = (0.05, 0.06, 0.08)
    scene.world = world
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    for frame, x in ((1, -1.2), (10, 1.2)):  # a slow dolly across
        cam.location = (x, -6.0, 1.6)
        cam.rotation_euler = (Vector((0, 0, 1.0)) - cam.location).to_track_quat("-Z", "Y").to_euler()
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)

    scene.frame_start, scene.frame_end = 1, 10
    scene.render.resolution_x, scene.render.resolution_y = args.size
    scene.render.engine = "CYCLES" if args.engine == "CYCLES" else eevee_engine()
    if args.engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.samples = 16
    scene.render.image_settings.file_format = "PNG"
    for how in ("neural", "native"):
        s.final_render = how
        scene.render.filepath = str(out / how / "frame_####")
        bpy.ops.wm.save_mainfile()
        start = time.perf_counter()
        bpy.ops.render.render(animation=True)
        print(f"{how}: 10 frames in {time.perf_counter() - start:.1f} s -> {out / how}")
    neuvol.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main())
