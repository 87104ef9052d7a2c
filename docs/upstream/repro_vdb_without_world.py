"""Blender 5.0 renders a VDB Volume object invisible in a scene without a World (Cycles).

    python docs/upstream/repro_vdb_without_world.py [VDB]      # in an environment with the PyPI bpy

A 32^3 grid of density 1 (written with Blender's own OpenVDB module when no VDB is given) is
looked at through an orthographic camera along z; the Volume object spans a unit box, Principled
Volume density 2, `render.space` 'WORLD', so Beer-Lambert gives alpha 1 - exp(-2) = 0.865. The
script prints the mean alpha of the centre pixels with and without a World, and of a mesh cube
with the same material. Write-up: docs/upstream/cycles-vdb-without-world.md.
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import bpy
import numpy as np


def write_vdb(path: Path) -> None:
    bpy.utils.expose_bundled_modules()
    import openvdb

    grid = openvdb.FloatGrid()
    grid.copyFromArray(np.ones((32, 32, 32), np.float32))
    grid.name = "density"
    grid.transform = openvdb.createLinearTransform(1.0 / 32)
    openvdb.write(str(path), grids=[grid])


def material():
    m = bpy.data.materials.new("vol")
    m.use_nodes = True
    nodes = m.node_tree.nodes
    nodes.clear()
    shader, out = nodes.new("ShaderNodeVolumePrincipled"), nodes.new("ShaderNodeOutputMaterial")
    shader.inputs["Density"].default_value = 2.0
    m.node_tree.links.new(shader.outputs["Volume"], out.inputs["Volume"])
    return m


def alpha(vdb: str | None, world: bool, folder: Path) -> float:
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    if vdb:
        data = bpy.data.volumes.new("v")
        data.filepath = vdb
        data.render.space = "WORLD"
        obj = bpy.data.objects.new("v", data)
        obj.location = (-0.5, -0.5, -0.5)  # the grid spans [0, 1]^3 in its object space
        data.materials.append(material())
    else:
        mesh = bpy.data.meshes.new("cube")
        v = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
        mesh.from_pydata(v, [], [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
        mesh.materials.append(material())
        obj = bpy.data.objects.new("cube", mesh)
    scene.collection.objects.link(obj)
    cam_data = bpy.data.cameras.new("c")
    cam_data.type, cam_data.ortho_scale = "ORTHO", 1.0
    cam = bpy.data.objects.new("c", cam_data)
    cam.location = (0.0, 0.0, 3.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    if world:
        scene.world = bpy.data.worlds.new("w")
        scene.world.color = (0.0, 0.0, 0.0)
    scene.render.engine = "CYCLES"
    scene.cycles.device, scene.cycles.samples = "CPU", 64
    scene.render.film_transparent = True
    scene.render.resolution_x = scene.render.resolution_y = 16
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(folder / "a.exr")
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(str(folder / "a.exr"))
    px = np.array(image.pixels[:], dtype=np.float32).reshape(16, 16, 4)
    return float(px[4:12, 4:12, 3].mean())


def main() -> int:
    folder = Path(tempfile.mkdtemp())
    vdb = sys.argv[1] if len(sys.argv) > 1 else str(folder / "ones.vdb")
    if len(sys.argv) == 1:
        write_vdb(Path(vdb))
    rows = [("VDB, no World", alpha(vdb, False, folder)), ("VDB, black World", alpha(vdb, True, folder)),
            ("mesh cube, no World", alpha(None, False, folder))]
    print(f"Blender {bpy.app.version_string}; Beer-Lambert: {1 - np.exp(-2.0):.3f}")
    for name, a in rows:
        print(f"  {name:22s} alpha {a:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
