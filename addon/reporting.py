"""Telling the user: operator errors and console notices.

A `NeuvolError` (one line naming the file and the problem) becomes `self.report({'ERROR'}, ...)`
and `{'CANCELLED'}`, which a script calling `bpy.ops.neuvol.*` receives as a RuntimeError with
that message; anything else is a bug and keeps its traceback. Notices that are not an operator's
outcome (e.g. "rendering on the CPU (no NVIDIA driver ...)") go to the console, each text once
per session, however many assets, frames and redraws meet it.
"""
from __future__ import annotations

import functools

import bpy

from ..core.errors import NeuvolError

_said: set[str] = set()


def notice_once(message: str) -> None:
    if message not in _said:
        _said.add(message)
        print(f"neuvol: {message}")


def reports_errors(method):
    """For execute(self, context) and invoke(self, context, event); Blender checks the arity."""

    def guarded(self, call):
        try:
            return call()
        except NeuvolError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}

    if method.__code__.co_argcount == 3:
        @functools.wraps(method)
        def with_event(self, context, event):
            return guarded(self, lambda: method(self, context, event))
        return with_event

    @functools.wraps(method)
    def without_event(self, context):
        return guarded(self, lambda: method(self, context))
    return without_event


def redraw(*area_types: str) -> None:
    """Redraw every area of these types in every window: news from a timer or a worker shows."""
    wm = bpy.context.window_manager
    for window in wm.windows if wm is not None else ():
        for area in window.screen.areas:
            if area.type in area_types:
                area.tag_redraw()
