"""Which neural objects a render shows, where, and how.

Each neural object renders one of two ways (`obj.neuvol.final_render`, FINAL_RENDERS): ray-marched
and composited into the frame (addon/render/final.py), or decoded into a native Volume the engine
lights (addon/render/native_volume.py).

Which objects, and where: those a depsgraph shows, as Blender decides for its own objects
(`placements`). Each object placed directly in the scene and every instance of it — collection
instances, linked or appended collections, Geometry Nodes Object/Collection Info, particle
instancing — is a `Placement` with its own world matrix. A render's own depsgraph (evaluated by
Blender per view layer, in render mode) applies Blender's render visibility; on top of it a
directly placed object follows `renders_in`: the object's camera icon (`hide_render`) and every
collection above it in the view layer (not excluded, camera icon on, not Holdout or Indirect
Only, which neural renders cannot honour), and not the object's own Holdout.
"""
from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from ...core.util.choices import Choice, values
from ..scene.objects import is_neural
from ..scene.storage import expects_asset

FINAL_RENDERS = (
    Choice("neural", "Neural", "Ray-march the asset at every rendered frame and composite it into the render "
                               "by depth (fast; no shadows or light on the scene)"),
    Choice("native", "Native Volume", "Decode each rendered frame into a VDB that a native Volume object "
                                      "shows, so the render engine lights it (shadows, scattering)"),
)
NEURAL, NATIVE = values(FINAL_RENDERS)


@dataclass(frozen=True)
class Placement:
    """One neural object where a depsgraph shows it: placed directly, or one instance of it."""

    obj: object               # the original object: its settings, asset and look
    matrix_world: np.ndarray  # (4, 4) its placement (the instance's matrix for an instance)
    key: str                  # unique among one depsgraph's placements (names the object and its instancer)
    instancer: str | None = None  # the name of what instances it; None: placed directly

    @property
    def label(self) -> str:
        """How messages name it: the object, and for an instance what instances it."""
        return self.obj.name if self.instancer is None else f"{self.obj.name} (instanced by {self.instancer})"


def direct(obj) -> Placement:
    """The object where it is placed itself (its own world matrix)."""
    return Placement(obj, np.array(obj.matrix_world, dtype=np.float64), obj.name)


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


def wanted(obj, how: str) -> bool:
    """A neural object given an asset whose Final Render is `how` (a missing asset file is then
    an error where it renders, not a reason to leave the object out)."""
    return is_neural(obj) and obj.neuvol.final_render == how and expects_asset(obj)


def placements(depsgraph, keep) -> list[Placement]:
    """Every placement of an object for which `keep(obj)` holds that `depsgraph` shows (see the
    module docstring); in a render-mode depsgraph, directly placed objects also pass `renders_in`
    for its view layer."""
    render = depsgraph.mode == "RENDER"
    view_layer = depsgraph.view_layer
    out = []
    for inst in depsgraph.object_instances:  # the iterator reuses its item: read everything now
        original = (inst.instance_object if inst.is_instance else inst.object).original
        if not keep(original):
            continue
        instancer = None
        if inst.is_instance:
            if render and original.hide_render:
                continue
            instancer = inst.parent.original.name
            key = f"{instancer}/{original.name}/{tuple(inst.persistent_id)}"
        else:
            if render and not renders_in(original, view_layer):
                continue
            key = original.name
        out.append(Placement(original, np.array(inst.matrix_world, dtype=np.float64), key, instancer))
    return out


def final_objects(scene, how: str) -> list:
    """The scene's neural objects given an asset whose Final Render is `how` (`wanted`)."""
    return [o for o in scene.objects if wanted(o, how)]


def neural_objects(scene, view_layer, how: str) -> list:
    """Those of `final_objects` that `view_layer` renders, and the objects its depsgraph shows only
    as instances (a collection instance of a collection the view layer excludes, Geometry Nodes)."""
    found = {o.session_uid: o for o in final_objects(scene, how) if renders_in(o, view_layer)}
    if not any(wanted(o, how) for o in bpy.data.objects):
        return list(found.values())
    depsgraph = view_layer.depsgraph
    depsgraph.update()  # the view layer's own evaluation may predate its latest change
    for p in placements(depsgraph, lambda o: wanted(o, how)):
        if p.instancer is not None:
            found.setdefault(p.obj.session_uid, p.obj)
    return list(found.values())
