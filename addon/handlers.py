"""Connecting the add-on's functions to `bpy.app.handlers`, once each, and taking them off again.

Each module that reacts to Blender events lists its (handler list name, function) pairs; these
two functions are the only place that touches the lists, so registering twice never doubles a
handler and unregistering leaves the artist's own handlers alone.
"""
from __future__ import annotations

from collections.abc import Iterable

import bpy


def connect(pairs: Iterable[tuple[str, object]]) -> None:
    for name, fn in pairs:
        if fn not in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).append(fn)


def disconnect(pairs: Iterable[tuple[str, object]]) -> None:
    for name, fn in pairs:
        if fn in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).remove(fn)
