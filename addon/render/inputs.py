"""From an object's Look settings and a Blender camera/view to the core renderer's inputs."""
from __future__ import annotations

import numpy as np

from ...core.errors import NeuvolError
from ...core.render.camera import Camera
from ...core.render.cpu_renderer import RenderSettings
from ...core.render.transfer import TransferFunction
from ..scene.placement import box_to_world

COMPOSITE_DEPTH_THRESHOLD = 1e-3
"""The depth a neural render is laid into the scene at, in F12 and in the viewport alike: where its
opacity first reaches 0.1 %, i.e. where the volume starts. At the renderer's 0.1 thin smoke would
count as far away and vanish behind any wall; this way a surface inside a volume is seen through
all of it instead of poking out."""


def tf_points(texture, resolution: int = 256) -> np.ndarray:
    """(R, 5) control points [x, r, g, b, a] sampling the texture's color ramp at texel centres.

    Sampling at (i + .5) / R reproduces the renderer's TF texture exactly, whatever the ramp's
    interpolation mode (ease, B-spline, constant) or repeated positions.
    """
    ramp = texture.color_ramp
    xs = (np.arange(resolution) + 0.5) / resolution
    rows = np.empty((resolution, 5))
    rows[:, 0] = xs
    for i, x in enumerate(xs):
        rows[i, 1:] = ramp.evaluate(float(x))
    rows[:, 1:] = np.clip(rows[:, 1:], 0.0, 1.0)
    return rows


def transfer_function(obj):
    s = obj.neuvol
    if s.transfer_function is None or s.transfer_function.color_ramp is None:
        points = np.array([[0.0, 0, 0, 0, 0], [1.0, 1, 1, 1, 1]])
    else:
        points = tf_points(s.transfer_function)
    return TransferFunction(points, opacity_scale=s.density_scale, name=f"{obj.name} transfer function")


def render_settings(obj, **overrides):
    s = obj.neuvol
    return RenderSettings(mode=s.mode, step=s.step_size, iso_value=s.iso_value, shading=s.shading, **overrides)


def composite_settings(obj, **overrides):
    """render_settings for a render laid into the scene by depth (F12 and the viewport)."""
    return render_settings(obj, depth_threshold=COMPOSITE_DEPTH_THRESHOLD, **overrides)


def scene_camera(scene, depsgraph):
    """core Camera for the scene camera, as `depsgraph` evaluated it, at the scene's output resolution."""
    if scene.camera is None:
        raise NeuvolError(f"scene {scene.name!r} has no camera")
    cam = scene.camera.evaluated_get(depsgraph)
    r = scene.render
    width = max(1, int(r.resolution_x * r.resolution_percentage / 100))
    height = max(1, int(r.resolution_y * r.resolution_percentage / 100))
    projection = cam.calc_matrix_camera(depsgraph, x=width, y=height, scale_x=r.pixel_aspect_x,
                                        scale_y=r.pixel_aspect_y)
    view = cam.matrix_world.normalized().inverted()
    return Camera(np.array(view, dtype=np.float64), np.array(projection, dtype=np.float64), width, height)


def view_camera(region, region_3d, scale: int = 1):
    """core Camera for a 3D viewport region (what the overlay draws), optionally downscaled."""
    width = max(1, -(-region.width // scale))
    height = max(1, -(-region.height // scale))
    return Camera(np.array(region_3d.view_matrix, dtype=np.float64),
                  np.array(region_3d.window_matrix, dtype=np.float64), width, height)


def object_box(obj) -> np.ndarray:
    return box_to_world(obj.matrix_world)
