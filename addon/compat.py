"""What differs between the Blender versions the extension supports (4.2 LTS, 4.5 LTS, 5.0).

Every version check lives here, as a test for the feature itself rather than for a version
number, so a point release that adds or drops a feature is handled by what it has:

| feature | 4.2 | 4.5 | 5.0 |
|---|---|---|---|
| `PATH_SUPPORTS_BLEND_RELATIVE` path option (no '//' warning) | no | yes | yes |
| OpenVDB Python module | `pyopenvdb` (not in the PyPI `bpy`) | `openvdb`, after `expose_bundled_modules()` | same |
| compositor | `scene.node_tree`, Composite node | same | `scene.compositing_node_group`, Group Output |
| EEVEE engine id | `BLENDER_EEVEE_NEXT` | same | `BLENDER_EEVEE` |
| a new material's node tree | after `use_nodes = True` | same | always (the flag is deprecated) |

`notes()` gives the one-line notes the panel shows where this Blender lacks something.
"""
from __future__ import annotations

import bpy

from ..core.errors import NeuvolError
from ..core.volume.files import import_openvdb

BLEND_RELATIVE: set[str] = (
    {"PATH_SUPPORTS_BLEND_RELATIVE"}
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else set())
"""Options for a file-path property that accepts '//' paths: Blender 4.5+ warns without it, 4.2
refuses to register a property that names it."""

COMPOSITOR_NODE_GROUP: bool = "compositing_node_group" in bpy.types.Scene.bl_rna.properties
"""5.0 keeps the compositor in a node group ending in a Group Output; 4.2-4.5 in scene.node_tree."""
COMPOSITOR_MATH: str = "ShaderNodeMath" if COMPOSITOR_NODE_GROUP else "CompositorNodeMath"
"""The compositor's Math node: 5.0 shares the shader one."""


def node_material(name: str):
    """A new material with a node tree (5.0 materials always have one; before, use_nodes makes it)."""
    material = bpy.data.materials.new(name)
    if material.node_tree is None:
        material.use_nodes = True
    return material


def eevee_engine() -> str:
    """The EEVEE render engine's identifier (renamed back to BLENDER_EEVEE in 5.0)."""
    items = {e.identifier for e in bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items}
    return "BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in items else "BLENDER_EEVEE"


def expose_bundled_modules() -> None:
    """Put the Python modules Blender bundles but hides (OpenVDB, OpenImageIO; 4.5+) on sys.path;
    before 4.5 they were importable directly."""
    expose = getattr(bpy.utils, "expose_bundled_modules", None)
    if expose is not None:
        expose()


_openvdb: tuple[bool, str] | None = None


def openvdb_status() -> tuple[bool, str]:
    """(available, reason when not) for the OpenVDB module core's VDB reading and writing use."""
    global _openvdb
    if _openvdb is None:
        expose_bundled_modules()
        try:
            import_openvdb()
            _openvdb = (True, "")
        except NeuvolError:
            _openvdb = (False, "this Blender's Python has no OpenVDB module")
    return _openvdb


def notes() -> list[str]:
    """What this Blender cannot do that the extension otherwise would, one line each."""
    ok, why = openvdb_status()
    if ok:
        return []
    return [f"No .vdb import, original preview, Decode to Volume or native final render: {why} (raw and npy work)"]
