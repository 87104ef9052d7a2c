"""Run panels' and preferences' `draw()` headless against the real RNA.

A background Blender has no regions to draw into, so `Layout` stands in for `bpy.types.UILayout`:
it accepts exactly the methods UILayout has (anything else is an AttributeError, as in Blender),
and checks what a real layout would reject or silently show broken: a property that does not
exist on its data, an operator that is not registered (or an operator property it lacks), an
icon name Blender does not know. What was drawn is kept in `lines` for assertions. Only the
standard library and bpy are used: the release-install run imports this in a bare bpy
environment.
"""
from __future__ import annotations

import re


class DrawError(AssertionError):
    pass


class _OperatorProperties:
    def __init__(self, idname: str, rna):
        object.__setattr__(self, "_idname", idname)
        object.__setattr__(self, "_rna", rna)

    def __setattr__(self, name, value):
        if name not in self._rna.properties:
            raise DrawError(f"operator {self._idname} has no property {name!r}")


class Layout:
    def __init__(self, bpy, lines: list | None = None):
        self._bpy = bpy
        self.lines = [] if lines is None else lines
        functions = bpy.types.UILayout.bl_rna.functions
        self._functions = set(functions.keys())
        self._icons = set(functions["label"].parameters["icon"].enum_items.keys())

    # sub-layouts and plain attributes -------------------------------------------------------
    use_property_split = use_property_decorate = enabled = active = alert = False
    scale_x = scale_y = 1.0
    alignment = "EXPAND"

    def _child(self, *_args, **_kwargs) -> "Layout":
        return Layout(self._bpy, self.lines)

    row = column = box = split = grid_flow = column_flow = _child

    def __getattr__(self, name):
        if name.startswith("_") or name not in self._functions:
            raise AttributeError(f"UILayout has no attribute {name!r}")
        self.lines.append(("unchecked", name))  # a real UILayout method this stand-in does not check
        return self._child

    # checked calls ------------------------------------------------------------------------
    def _icon(self, icon: str) -> None:
        if icon not in self._icons:
            raise DrawError(f"unknown icon {icon!r}")

    def _property(self, data, name: str) -> None:
        if data is None:
            raise DrawError(f"prop {name!r} drawn on None")
        key = re.fullmatch(r'\["(.+)"\]', name)
        if key is not None:
            if key[1] not in data.keys():
                raise DrawError(f"{data!r} has no custom property {key[1]!r}")
        elif name not in data.bl_rna.properties:
            raise DrawError(f"{type(data).__name__} has no property {name!r}")

    def prop(self, data, property, text=None, icon="NONE", **_kwargs):
        self._property(data, property)
        self._icon(icon)
        self.lines.append(("prop", property))

    def prop_search(self, data, property, search_data, search_property, text=None, icon="NONE", **_kwargs):
        self._property(data, property)
        self._property(search_data, search_property)
        self._icon(icon)
        self.lines.append(("prop", property))

    def operator(self, operator, text=None, icon="NONE", **_kwargs):
        module, _, name = operator.partition(".")
        try:
            rna = getattr(getattr(self._bpy.ops, module), name).get_rna_type()
        except (AttributeError, KeyError):
            raise DrawError(f"operator {operator} is not registered") from None
        self._icon(icon)
        self.lines.append(("operator", operator))
        return _OperatorProperties(operator, rna)

    def label(self, text="", icon="NONE", **_kwargs):
        self._icon(icon)
        self.lines.append(("label", text))

    def progress(self, factor=0.0, type="BAR", text=""):
        self.lines.append(("progress", text))

    def template_color_ramp(self, data, property, expand=False):
        self._property(data, property)
        self.lines.append(("color_ramp", property))

    def separator(self, **_kwargs):
        pass

    def texts(self, kind: str = "label") -> list[str]:
        return [text for k, text in self.lines if k == kind]


class _Drawn:
    """`self` for a draw(): the layout, and the real instance's attributes (preferences)."""

    def __init__(self, layout: Layout, instance=None):
        self.layout = layout
        self._instance = instance

    def __getattr__(self, name):
        if self._instance is None:
            raise AttributeError(name)
        return getattr(self._instance, name)


def draw(bpy, cls, context, instance=None) -> Layout | None:
    """Run `cls.draw` (after its poll) and return the layout it filled; None when poll says no."""
    poll = getattr(cls, "poll", None)
    if poll is not None and not poll(context):
        return None
    layout = Layout(bpy)
    cls.draw(_Drawn(layout, instance), context)
    return layout
