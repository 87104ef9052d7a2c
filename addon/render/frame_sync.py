"""Sequence assets follow the scene frame, in the viewport overlay and in "Render Neural Volume".

A sequence asset's time is its source frame numbers (core: docs/asset-format.md), so scene frame
f shows source frame f + offset, where the offset is the object's `neuvol_frame_offset` ID
property (0 when absent: a cache baked from frame 1 plays from scene frame 1). Sub-frames
(motion blur, fractional frame steps) reach the asset as fractional times, which it
interpolates between keyframes; outside the source frames the first or last frame holds, as a
native VDB sequence does.
"""
from __future__ import annotations

import math

import bpy

from ..scene.storage import has_asset, load_object_asset

OFFSET_KEY = "neuvol_frame_offset"


def object_time(obj, scene=None, asset=None) -> float | None:
    """The source frame an object shows at the scene's current frame; None for a single volume.
    `asset`: what is shown (a training snapshot), when it is not the object's asset."""
    asset = asset if asset is not None else load_object_asset(obj)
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


def whole_frames(asset) -> list[int]:
    """The source frames a decoded native sequence holds: every whole frame in the asset's range."""
    return list(range(math.ceil(asset.keyframes[0]), math.floor(asset.keyframes[-1]) + 1))


def sync_decoded(obj) -> bool:
    """Re-time the object's decoded native sequence to its current frame offset, so editing the
    offset moves both; True when it changed something."""
    from ..scene.sequences import native_timing

    decoded = obj.neuvol.decoded
    if decoded is None or decoded.type != "VOLUME" or not decoded.data.is_sequence or not has_asset(obj):
        return False
    frames = whole_frames(load_object_asset(obj))
    want = native_timing(frames[0], frames[-1], float(obj.get(OFFSET_KEY, 0.0)))
    v = decoded.data
    if (v.frame_start, v.frame_offset, v.frame_duration) == want:
        return False
    v.frame_start, v.frame_offset, v.frame_duration = want
    return True


@bpy.app.handlers.persistent
def on_depsgraph_update(scene, *_args) -> None:
    """depsgraph_update_post: an edited Frame Offset re-times the decoded sequence (the preview
    sees the offset through its view key)."""
    for obj in scene.objects:
        s = getattr(obj, "neuvol", None)
        if s is not None and s.is_neural and s.decoded is not None:
            try:
                sync_decoded(obj)
            except Exception:  # noqa: BLE001 - a broken asset is reported where it is used
                continue


@bpy.app.handlers.persistent
def on_frame_change(scene, *_args) -> None:
    """frame_change_post: previews of sequence objects restart at the new time, and objects
    rendered as native volumes show the new frame."""
    if _has_sequence(scene):
        from . import viewport

        viewport.invalidate()
    from .native_volume import show_frames
    from .renderer_cache import notice_once

    try:
        show_frames(scene, render=False)
    except Exception as e:  # noqa: BLE001 - a frame change must not fail; say why once per text
        notice_once(f"native volume frame not shown: {e}")


HANDLERS = (("frame_change_post", on_frame_change), ("depsgraph_update_post", on_depsgraph_update))
