"""neuvol: fV-SRN neural volumes for Blender and Python.

This file is both the Blender extension entry point and the `neuvol` package root. It imports
nothing heavy so `import neuvol.core` works outside Blender; `register()` pulls in the add-on.
"""


def register() -> None:
    from .addon import register as _register  # bpy: the add-on exists only inside Blender

    _register()


def unregister() -> None:
    from .addon import unregister as _unregister  # bpy: the add-on exists only inside Blender

    _unregister()
