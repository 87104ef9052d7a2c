"""Which source frame of a sequence asset an object shows at a scene frame.

A sequence asset's time is its source frame numbers (docs/asset-format.md), so scene frame f
shows source frame f + offset, where the offset is the object's `neuvol_frame_offset` ID
property (0 when absent: a cache baked from frame 1 plays from scene frame 1). Sub-frames
(motion blur, fractional frame steps) reach the asset as fractional times, which it
interpolates between keyframes; outside the source frames the first or last frame holds, as a
native VDB sequence does. Every renderer (viewport, Render Neural Volume, F12, native decodes)
takes its time from `object_time`.
"""
from __future__ import annotations

import math

import bpy

from .storage import load_object_asset

OFFSET_KEY = "neuvol_frame_offset"


def object_time(obj, scene=None, asset=None, ahead: int = 0) -> float | None:
    """The source frame an object shows at the scene's current frame (or `ahead` frames later);
    None for a single volume. `asset`: what is shown (a training snapshot), when it is not the
    object's asset."""
    asset = asset if asset is not None else load_object_asset(obj)
    keys = asset.keyframes
    if len(keys) == 1:
        return None
    scene = scene if scene is not None else bpy.context.scene
    t = scene.frame_current + ahead + scene.frame_subframe + float(obj.get(OFFSET_KEY, 0.0))
    return min(max(t, keys[0]), keys[-1])


def whole_frames(asset) -> list[int]:
    """The source frames a decoded native sequence holds: every whole frame in the asset's range."""
    return list(range(math.ceil(asset.keyframes[0]), math.floor(asset.keyframes[-1]) + 1))
