"""Everything that touches bpy lives in this package; `register()` wires it into Blender.

One protocol for every module: it lists its `CLASSES` (registered with `bpy.utils`), its
`HANDLERS` ((`bpy.app.handlers` list name, function) pairs, connected by addon/handlers.py) and
may define `register()` / `unregister()` for what is neither (properties on Blender's types,
menus, the draw handler, the GPU backend, caches). `MODULES` is the order; `unregister()` undoes
it in reverse. Only the extension's own `register()` (the package root) imports this package,
so `import neuvol` stays free of bpy outside Blender.
"""
from __future__ import annotations

import threading

import bpy

from . import compat, handlers, jobs, package, preferences, properties
from .jobs import training_input, training_python
from .operators import compress, decode, files, import_volume, render_image, tf_presets
from .render import final, frame_sync, glsl_backend, renderer_cache, viewport
from .scene import storage
from .ui import panels

MODULES = (preferences, properties, jobs, training_input, training_python, storage, glsl_backend, renderer_cache,
           viewport, frame_sync, final, import_volume, compress, decode, render_image, files, tf_presets, panels)

_registered: list = []  # (module, its classes registered so far), undone in reverse


def register() -> None:
    compat.expose_bundled_modules()  # OpenVDB for .vdb reading and writing (Blender 4.5+)
    package.use_user_caches()
    # Walking the caches is file system work: on a thread, not at start-up's expense.
    threading.Thread(target=package.prune_user_caches, args=(package.user_dir("blends"),), daemon=True).start()
    for module in MODULES:
        classes = []
        _registered.append((module, classes))
        for cls in getattr(module, "CLASSES", ()):
            bpy.utils.register_class(cls)
            classes.append(cls)
    for module in MODULES:
        handlers.connect(getattr(module, "HANDLERS", ()))
        if hasattr(module, "register"):
            module.register()


def unregister() -> None:
    for module, _ in reversed(_registered):
        if hasattr(module, "unregister"):
            module.unregister()
        handlers.disconnect(getattr(module, "HANDLERS", ()))
    while _registered:
        _, classes = _registered.pop()
        for cls in reversed(classes):
            bpy.utils.unregister_class(cls)
