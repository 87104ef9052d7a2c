"""Turning user mistakes into operator errors.

A `NeuvolError` (one line naming the file and the problem) becomes `self.report({'ERROR'}, ...)`
and `{'CANCELLED'}`, which a script calling `bpy.ops.neuvol.*` receives as a RuntimeError with
that message; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import functools


def reports_errors(method):
    """For execute(self, context) and invoke(self, context, event); Blender checks the arity."""

    def guarded(self, call):
        from ..core.errors import NeuvolError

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
