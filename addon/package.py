"""Where the extension lives: its Python package name inside Blender and its directories.

Inside Blender the package is `bl_ext.<repo>.neuvol`; as a pip install it is `neuvol`. Every
lookup (preferences, user data, the training subprocess) derives from `__package__` so both work.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

ROOT_PACKAGE: str = __package__.rpartition(".")[0]
ROOT_DIR: Path = Path(__file__).resolve().parent.parent


def user_dir(*parts: str) -> Path:
    """A writable directory for caches (VDB previews, training inputs), created on demand.

    Blender gives extensions a per-user directory; when the package is registered without being
    installed as an extension (a plain `import neuvol; neuvol.register()`), there is none, so the
    system temp directory stands in.
    """
    import bpy

    try:
        base = Path(bpy.utils.extension_path_user(ROOT_PACKAGE, create=True))
    except ValueError:
        base = Path(tempfile.gettempdir()) / "neuvol"
    path = base.joinpath(*parts)
    os.makedirs(path, exist_ok=True)
    return path
