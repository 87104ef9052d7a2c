"""Sequence assets follow the scene frame (the time rule: addon/scene/scene_time.py): on a frame
change the viewport previews of sequence objects restart at the new time and objects rendered as
native volumes show the new frame; an edited Frame Offset re-times a decoded native sequence."""
from __future__ import annotations

import threading

import bpy

from ..reporting import notice_once
from ..scene.objects import is_neural
from ..scene.scene_time import OFFSET_KEY, whole_frames
from ..scene.sequences import native_timing
from ..scene.storage import has_asset, load_object_asset
from . import viewport
from .native_volume import show_frames


def _has_sequence(scene) -> bool:
    for obj in scene.objects:
        if not is_neural(obj) or not has_asset(obj):
            continue
        try:
            if len(load_object_asset(obj).keyframes) > 1:
                return True
        except Exception:  # a broken asset is reported where it is drawn or rendered
            continue
    return False


def sync_decoded(obj) -> bool:
    """Re-time the object's decoded native sequence to its current frame offset, so editing the
    offset moves both; True when it changed something."""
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
        if is_neural(obj) and obj.neuvol.decoded is not None:
            try:
                sync_decoded(obj)
            except Exception:  # noqa: BLE001 - a broken asset is reported where it is used
                continue


@bpy.app.handlers.persistent
def on_frame_change(scene, depsgraph=None) -> None:
    """frame_change_post of the artist's frame changes: previews of sequence objects restart at
    the new time, and objects rendered as native volumes show the new frame. Not for a render's
    own evaluation (a render-mode depsgraph, on the render thread in an interactive render, where
    nothing may write Blender data): the render shows its frames itself (addon/render/final.py)."""
    if (depsgraph is not None and depsgraph.mode == "RENDER") or threading.current_thread() is not threading.main_thread():
        return
    if _has_sequence(scene):
        viewport.invalidate()
    try:
        show_frames(scene, render=False)
    except Exception as e:  # noqa: BLE001 - a frame change must not fail; say why once per text
        notice_once(f"native volume frame not shown: {e}")


HANDLERS = (("frame_change_post", on_frame_change), ("depsgraph_update_post", on_depsgraph_update))
