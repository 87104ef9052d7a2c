"""Everything that touches bpy lives in this package; `register()` wires it into Blender.

Submodules are imported inside register() so that `import neuvol` (and the bpy-free
`addon.jobs.training_process`) stays cheap outside Blender, and core is only imported when an operator runs.
"""
from __future__ import annotations

_registered: list = []


def _modules():
    from . import jobs, preferences, properties
    from .operators import compress, decode, files, import_volume, render_image, tf_presets
    from .ui import panels

    return (preferences, properties, jobs, import_volume, compress, decode, render_image, files,
            tf_presets, panels)


def register() -> None:
    import bpy

    from . import compat, handlers, jobs, properties
    from .jobs import training_input
    from .operators import files, import_volume
    from .package import user_dir
    from .render import final, frame_sync, glsl_backend, viewport
    from .scene import storage

    compat.expose_bundled_modules()  # OpenVDB for .vdb reading and writing (Blender 4.5+)
    training_input.remove_stale(user_dir("blends"))
    for module in _modules():
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
            _registered.append(cls)
    properties.register_properties()
    storage.register_handlers()
    handlers.connect(frame_sync.HANDLERS + final.HANDLERS)
    jobs.register()
    glsl_backend.register_backend()
    viewport.register_overlay()
    bpy.types.TOPBAR_MT_file_import.append(import_volume.menu_import)
    bpy.types.TOPBAR_MT_file_external_data.append(files.menu_external_data)


def unregister() -> None:
    import bpy

    from . import handlers, jobs, properties
    from .jobs import training_python
    from .operators import files, import_volume
    from .render import final, frame_sync, glsl_backend, renderer_cache, viewport
    from .scene import storage

    bpy.types.TOPBAR_MT_file_external_data.remove(files.menu_external_data)
    bpy.types.TOPBAR_MT_file_import.remove(import_volume.menu_import)
    jobs.unregister()
    viewport.unregister_overlay()
    renderer_cache.clear()
    glsl_backend.unregister_backend()
    handlers.disconnect(frame_sync.HANDLERS + final.HANDLERS)
    storage.unregister_handlers()
    properties.unregister_properties()
    training_python.forget()
    while _registered:
        bpy.utils.unregister_class(_registered.pop())
