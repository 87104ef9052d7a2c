"""The scene's colour management for the viewport preview: a 3D lookup table and two numbers.

The 3D view colour-manages what its engine draws, but a POST_VIEW draw handler draws after that,
into display space: a preview that wrote scene-linear values would skip the view transform, look,
exposure and gamma that F12 applies. So `glsl/preview.frag` maps its colour the way Blender's
OpenColorIO processor does: times 2^exposure (scene linear), through the look, view transform and
display (the LUT), then to the power 1/gamma (display space). The LUT is baked by Blender itself:
a grid of scene-linear colours saved with `Image.save_render` through a scratch scene that carries
the display, view, look and white balance, read back raw.

Which settings apply follows Blender's 3D view (source/blender/draw/intern/draw_color_management.cc):
Solid and Wireframe shading show the display's default view (Standard) and nothing else, Material
Preview the view transform and look, and with the scene's lights or world (always in Rendered with
them, or Workbench's Rendered) every render setting. RGB curves are not applied (a known gap).

The LUT maps the premultiplied colour, so over black, and wherever the volume is opaque, the
preview is what F12 shows; over a lit background a half-transparent pixel is composited in display
space instead of scene linear, which brightens it a little.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import bpy
import gpu
import numpy as np

from ..reporting import notice_once, redraw

SIZE = 33
"""Grid points per axis (glsl/preview.frag's LUT_SIZE)."""
LOG_MIN, LOG_MAX = -10.0, 6.0
"""The shaper (LUT_LOG_MIN, LUT_LOG_MAX): a component c sits at grid coordinate
(log2(c + 2^LOG_MIN) - LOG_MIN) / (LOG_MAX - LOG_MIN), so 0 is the first point, points are half a
stop apart, and values up to 64 are kept."""
KEEP = 8  # LUTs kept (a handful of view transforms at most; exposure and gamma need none)


@dataclass(frozen=True)
class DisplaySettings:
    """What the 3D view applies to colour, as plain values."""

    display: str
    view: str = "Standard"
    look: str = "None"
    white_balance: tuple = (False, 6500.0, 10.0)  # use, temperature, tint (Blender 4.3+)
    exposure: float = 0.0
    gamma: float = 1.0

    @property
    def lut_key(self) -> tuple:
        """What the LUT depends on (exposure and gamma are applied around it)."""
        return (self.display, self.view, self.look, self.white_balance)


def display_settings(scene, shading=None) -> DisplaySettings:
    """The colour settings the 3D view applies under `shading` (a View3DShading; None: F12's)."""
    v = scene.view_settings
    display = scene.display_settings.display_device
    if shading is not None:
        workbench = scene.render.engine == "BLENDER_WORKBENCH"
        material, rendered = shading.type == "MATERIAL", shading.type == "RENDERED"
        scene_lit = ((material and (shading.use_scene_lights or shading.use_scene_world))
                     or (rendered and (shading.use_scene_lights_render or shading.use_scene_world_render)))
        if not ((workbench and rendered) or scene_lit):
            if material or rendered:
                return DisplaySettings(display, v.view_transform, v.look)
            return DisplaySettings(display)
    balance = (bool(getattr(v, "use_white_balance", False)), float(getattr(v, "white_balance_temperature", 6500.0)),
               float(getattr(v, "white_balance_tint", 10.0)))
    return DisplaySettings(display, v.view_transform, v.look, balance, float(v.exposure), float(v.gamma))


def grid() -> np.ndarray:
    """The scene-linear value of each of the SIZE grid points along an axis."""
    u = np.linspace(0.0, 1.0, SIZE)
    return np.exp2(LOG_MIN + u * (LOG_MAX - LOG_MIN)) - np.exp2(LOG_MIN)


def _grid_colours() -> np.ndarray:
    c = grid()
    b, g, r = np.meshgrid(c, c, c, indexing="ij")  # red fastest: a 3D texture's x
    return np.stack([r, g, b], axis=-1)


def standard_lut() -> np.ndarray:
    """The sRGB encoding of the grid: Standard on an sRGB display, shown until a bake is ready."""
    c = np.clip(_grid_colours(), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def bake(settings: DisplaySettings) -> np.ndarray:
    """(SIZE, SIZE, SIZE, 3) display values of the grid (blue, green, red index order) under the
    display, view, look and white balance of `settings`, by Blender's colour management. Writes
    data-blocks (a scratch scene and images, removed again): not from a draw handler."""
    scene = bpy.data.scenes.new("neuvol display lut")
    image = bpy.data.images.new("neuvol display lut", SIZE * SIZE, SIZE, float_buffer=True)
    shown = None
    try:
        scene.display_settings.display_device = settings.display
        v = scene.view_settings
        v.view_transform, v.look = settings.view, settings.look
        if hasattr(v, "use_white_balance"):
            v.use_white_balance, v.white_balance_temperature, v.white_balance_tint = settings.white_balance
        out = scene.render.image_settings
        out.file_format, out.color_mode, out.color_depth = "PNG", "RGB", "16"
        colours = _grid_colours().reshape(SIZE, SIZE * SIZE, 3)  # image rows: blue; columns: green, red
        rgba = np.concatenate([colours, np.ones(colours.shape[:2] + (1,))], axis=-1)
        image.pixels.foreach_set(np.ascontiguousarray(rgba, dtype=np.float32).ravel())
        with tempfile.TemporaryDirectory(prefix="neuvol-lut-") as folder:  # a scratch file, not data
            path = os.path.join(folder, "lut.png")
            image.save_render(path, scene=scene)
            shown = bpy.data.images.load(path)
            shown.colorspace_settings.name = "Non-Color"  # the display values as written
            pixels = np.empty(SIZE ** 3 * 4, dtype=np.float32)
            shown.pixels.foreach_get(pixels)
    finally:
        for block in (shown, image):
            if block is not None:
                bpy.data.images.remove(block)
        bpy.data.scenes.remove(scene)
    return pixels.reshape(SIZE, SIZE, SIZE, 4)[..., :3]


_tables: dict[tuple, np.ndarray] = {}  # lut_key -> baked values (at most KEEP)
_textures: dict[tuple, object] = {}  # lut_key -> GPUTexture of those values
_due: dict[tuple, DisplaySettings] = {}
STANDARD = ("standard",)


def _table(key: tuple, values: np.ndarray) -> None:
    while len(_tables) >= KEEP:
        oldest = next(iter(_tables))
        del _tables[oldest]
        _textures.pop(oldest, None)
    _tables[key] = values


def _texture(key: tuple):
    if key not in _textures:
        values = _tables[key]
        rgba = np.concatenate([values, np.ones(values.shape[:3] + (1,))], axis=-1).astype(np.float32).ravel()
        _textures[key] = gpu.types.GPUTexture((SIZE, SIZE, SIZE), format="RGBA16F",
                                              data=gpu.types.Buffer("FLOAT", rgba.size, rgba))
    return _textures[key]


def lut(settings: DisplaySettings):
    """The LUT texture of `settings`, baked first if it is not yet (where data may be written)."""
    if settings.lut_key not in _tables:
        _table(settings.lut_key, bake(settings))
    return _texture(settings.lut_key)


def lut_for_drawing(settings: DisplaySettings):
    """In a draw handler, which may not create data: the LUT of `settings` once baked; until then a
    timer is asked to bake it (and redraw) and Standard's is drawn with."""
    if settings.lut_key in _tables:
        return _texture(settings.lut_key)
    _due[settings.lut_key] = settings
    if not bpy.app.timers.is_registered(_bake_due):
        bpy.app.timers.register(_bake_due, first_interval=0.0)
    return standard()


def standard():
    """The LUT texture of Standard on an sRGB display (computed, not baked)."""
    if STANDARD not in _tables:
        _tables[STANDARD] = standard_lut()
    return _texture(STANDARD)


def _bake_due() -> None:
    for key, settings in list(_due.items()):
        try:
            _table(key, bake(settings))
        except Exception as err:  # noqa: BLE001 - a timer must not raise; the preview keeps Standard's
            notice_once(f"viewport preview: could not apply the {settings.view} view transform ({err})")
            _table(key, standard_lut())
    _due.clear()
    redraw("VIEW_3D")


def unregister() -> None:
    if bpy.app.timers.is_registered(_bake_due):
        bpy.app.timers.unregister(_bake_due)
    _tables.clear()
    _textures.clear()
    _due.clear()
