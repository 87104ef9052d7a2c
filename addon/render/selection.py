"""Which neural objects a render shows, and how.

Each neural object renders one of two ways (`obj.neuvol.final_render`, FINAL_RENDERS): ray-marched
and composited into the frame (addon/render/final.py), or decoded into a native Volume the engine
lights (addon/render/native_volume.py). Which objects a view layer renders is decided as Blender
decides for its own objects: the object's camera icon (`hide_render`) and every collection above
it in the view layer (not excluded, camera icon on, not Holdout or Indirect Only, which neural
renders cannot honour), and not the object's own Holdout.
"""
from __future__ import annotations

from ...core.util.choices import Choice, values
from ..scene.objects import is_neural
from ..scene.storage import has_asset

FINAL_RENDERS = (
    Choice("neural", "Neural", "Ray-march the asset at every rendered frame and composite it into the render "
                               "by depth (fast; no shadows or light on the scene)"),
    Choice("native", "Native Volume", "Decode each rendered frame into a VDB that a native Volume object "
                                      "shows, so the render engine lights it (shadows, scattering)"),
)
NEURAL, NATIVE = values(FINAL_RENDERS)


def renders_in(obj, view_layer) -> bool:
    """Whether `view_layer` renders `obj` (see the module docstring for the rule)."""
    if obj.hide_render or getattr(obj, "is_holdout", False):
        return False

    def walk(layer, path):
        if layer.collection in obj.users_collection:
            yield path + [layer]
        for child in layer.children:
            yield from walk(child, path + [layer])

    for path in walk(view_layer.layer_collection, []):
        if all(not (lc.exclude or lc.holdout or lc.indirect_only or lc.collection.hide_render) for lc in path[1:]):
            return True
    return False


def final_objects(scene, how: str) -> list:
    """The scene's neural objects with an asset whose Final Render is `how`."""
    return [o for o in scene.objects if is_neural(o) and o.neuvol.final_render == how and has_asset(o)]


def neural_objects(scene, view_layer, how: str) -> list:
    """Those of `final_objects` that `view_layer` renders."""
    return [o for o in final_objects(scene, how) if renders_in(o, view_layer)]
