"""Scenes the final-render tests build in the real `bpy` (Cycles at a tiny size), and renders in a
fresh process as a farm node makes them."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from .blender import MODULE, REPO, bpy, core_module

W, H = 40, 30


def cycles(scene, transparent=True):
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.render.film_transparent = transparent
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100


def fuel_in_front_of_a_camera(context, fuel_asset):
    """The fuel asset (density x3) where its box maps, a camera looking at it along +y, Cycles."""
    from mathutils import Vector

    assert bpy.ops.neuvol.import_volume(filepath=str(fuel_asset)) == {"FINISHED"}
    obj = context.active_object
    obj.neuvol.density_scale = 3.0
    scene = context.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    target = Vector(obj.matrix_world.translation)
    cam.location = target + Vector((0.0, -6.0 * max(obj.scale), 0.0))
    cam.rotation_euler = (target - cam.location).to_track_quat("-Z", "Y").to_euler()
    cycles(scene)
    return obj, scene


def rendered(path) -> np.ndarray:
    return core_module("render.image_files").load_exr(path)[0]


def render_still(scene, path: Path) -> np.ndarray:
    """F12 of the scene's current frame (as `bpy.ops.render.render` runs it), read back."""
    scene.render.filepath = str(path)
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    return rendered(path)


def farm_render(blend: Path, out: Path, frame: int = 1, preferences: dict | None = None) -> subprocess.CompletedProcess:
    """`blender -b scene.blend -f N` as a fresh process on a farm node runs it: the extension enabled
    from the user's extensions (with these preferences), the file opened, one still written."""
    repo = next(r for r in bpy.context.preferences.extensions.repos if r.module == REPO)
    script = textwrap.dedent(f"""
        import bpy, addon_utils
        bpy.context.preferences.extensions.repos.new(name={REPO!r}, module={REPO!r},
                                                      custom_directory={repo.custom_directory!r}, source="USER")
        addon_utils.enable({MODULE!r}, default_set=True)
        for key, value in {preferences or {}!r}.items():
            setattr(bpy.context.preferences.addons[{MODULE!r}].preferences, key, value)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        scene = bpy.context.scene
        scene.frame_set({frame})
        scene.render.filepath = {str(out)!r}
        bpy.ops.render.render(write_still=True)
    """)
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          cwd=str(blend.parent))
