"""Float Blender Images holding renders: Render Neural Volume's result and, during an F12
render, each neural object's frame for the compositor."""
from __future__ import annotations

import bpy
import numpy as np

IMAGE_NAME = "Neural Volume Render"


def store_image(rgba: np.ndarray, name: str = IMAGE_NAME, pack: bool = True, data: bool = False):
    """Put a (H, W, 4) premultiplied float image into a float Blender Image (created or resized).
    pack: into the .blend as EXR (a generated image is not saved, so after reopening the file it
    would be black; packed as PNG it would lose the float values), with a fake user. data: values, not colours
    (Non-Color, no alpha: a depth image)."""
    height, width = rgba.shape[:2]
    image = bpy.data.images.get(name)
    if image is None or image.size[0] != width or image.size[1] != height or not image.is_float:
        if image is not None:
            bpy.data.images.remove(image)
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    image.alpha_mode = "NONE" if data else "PREMUL"
    if data:
        image.colorspace_settings.is_data = True
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
    image.update()
    if pack:  # and kept when the file is saved, though nothing in it uses the image
        image.file_format = "OPEN_EXR"
        image.pack()
        image.use_fake_user = True
    return image
