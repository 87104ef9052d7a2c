"""Sequence assets follow the scene frame, in the viewport overlay and in "Render Neural Volume".

A sequence asset's time is its source frame numbers (core: docs/asset-format.md), so scene frame
f shows source frame f + offset, where the offset is the object's `neuvol_frame_offset` ID
property (0 when absent: a cache baked from frame 1 plays from scene frame 1). Sub-frames
(motion blur, fractional frame steps) reach the asset as fractional times, which it
interpolates between keyframes; outside the source frames the first or last frame holds, as a
native VDB sequence does.
"""
from __future__ import annotations

import bpy

from .storage import has_asset, load_object_asset

OFFSET_KEY = "neuvol_frame_offset"


def object_time(obj, scene=None) -> float | None:
    """The source frame an object shows at the scene's current frame; None for a single volume."""
    asset = load_object_asset(obj)
    keys = asset.keyframes
    if len(keys) == 1:
        return None
    scene = scene if scene is not None else bpy.context.scene
    t = scene.frame_current + scene.frame_subframe + float(obj.get(OFFSET_KEY, 0.0))
    return min(max(t, keys[0]), keys[-1])


def _has_sequence(scene) -> bool:
    for obj in scene.objects:
        s = getattr(obj, "neuvol", None)
        if s is None or not s.is_neural or not has_asset(obj):
            continue
        try:
            if len(load_object_asset(obj).keyframes) > 1:
                return True
        except Exception:  # a broken asset is reported where it is drawn or rendered
            continue
    return False


@bpy.app.handlers.persistent
def on_frame_change(scene, *_args) -> None:
    """frame_change_post: previews of sequence objects restart at the new time."""
    if _has_sequence(scene):
        from . import overlay

        overlay.invalidate()


def register_handlers() -> None:
    if on_frame_change not in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.append(on_frame_change)


def unregister_handlers() -> None:
    if on_frame_change in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.remove(on_frame_change)
