"""Everything that touches bpy lives in this package; `register()` wires it into Blender.

Submodules are imported inside register() so that `import neuvol` (and the bpy-free
`addon.training`) stays cheap outside Blender, and core is only imported when an operator runs.
"""
from __future__ import annotations

_registered: list = []


def _modules():
    from . import (jobs, ops_compress, ops_decode, ops_files, ops_import, ops_render, preferences, properties,
                   tf_presets, ui)

    return (preferences, properties, jobs, ops_import, ops_compress, ops_decode, ops_render, ops_files,
            tf_presets, ui)


def register() -> None:
    import bpy

    from . import (compat, final_render, frames, gpu_render, handlers, jobs, ops_files, ops_import, overlay, properties,
                   storage, training_input)
    from .package import user_dir

    compat.expose_bundled_modules()  # OpenVDB for .vdb reading and writing (Blender 4.5+)
    training_input.remove_stale(user_dir("blends"))
    for module in _modules():
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
            _registered.append(cls)
    properties.register_properties()
    storage.register_handlers()
    handlers.connect(frames.HANDLERS + final_render.HANDLERS)
    jobs.register()
    gpu_render.register_backend()
    overlay.register_overlay()
    bpy.types.TOPBAR_MT_file_import.append(ops_import.menu_import)
    bpy.types.TOPBAR_MT_file_external_data.append(ops_files.menu_external_data)


def unregister() -> None:
    import bpy

    from . import (final_render, frames, gpu_render, handlers, jobs, ops_files, ops_import, overlay, properties, renderers,
                   storage, training_python)

    bpy.types.TOPBAR_MT_file_external_data.remove(ops_files.menu_external_data)
    bpy.types.TOPBAR_MT_file_import.remove(ops_import.menu_import)
    jobs.unregister()
    overlay.unregister_overlay()
    renderers.clear()
    gpu_render.unregister_backend()
    handlers.disconnect(frames.HANDLERS + final_render.HANDLERS)
    storage.unregister_handlers()
    properties.unregister_properties()
    training_python.forget()
    while _registered:
        bpy.utils.unregister_class(_registered.pop())
