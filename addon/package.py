"""Where the extension lives: its Python package name inside Blender, its directories and its
preferences.

Inside Blender the package is `bl_ext.<repo>.neuvol`; as a pip install it is `neuvol`. Every
lookup (preferences, user data, the training subprocess) derives from `__package__` so both work.
"""
from __future__ import annotations

import hashlib
import os
import sys
import tempfile
import uuid
from pathlib import Path

import bpy

ROOT_PACKAGE: str = __package__.rpartition(".")[0]
ROOT_DIR: Path = Path(__file__).resolve().parent.parent


def user_dir(*parts: str) -> Path:
    """A writable directory for caches (VDB previews, training inputs), created on demand.

    Blender gives extensions a per-user directory; when the package is registered without being
    installed as an extension (a plain `import neuvol; neuvol.register()`), there is none, so the
    system temp directory stands in.
    """
    try:
        base = Path(bpy.utils.extension_path_user(ROOT_PACKAGE, create=True))
    except ValueError:
        base = Path(tempfile.gettempdir()) / "neuvol"
    path = base.joinpath(*parts)
    os.makedirs(path, exist_ok=True)
    return path


_unsaved = [uuid.uuid4().hex[:12]]


def cache_dir(*parts: str) -> Path:
    """A cache folder of the open .blend's own (hand-over files, preview and decoded VDBs, assets
    trained before the first save), so two files with a "fuel" object never share one: keyed by
    the .blend's path, or while it is unsaved by a token that each new or opened file renews."""
    path = bpy.data.filepath
    if path:
        digest = hashlib.sha1(os.path.abspath(path).encode("utf-8")).hexdigest()[:10]
        key = f"{bpy.path.clean_name(Path(path).stem)[:40]}-{digest}"
    else:
        key = f"unsaved-{_unsaved[0]}"
    return user_dir("blends", key, *parts)


def renew_unsaved_key(*_args) -> None:
    """load_post: the next unsaved file gets cache folders of its own."""
    _unsaved[0] = uuid.uuid4().hex[:12]


def preferences():
    """The extension's preferences (addon/preferences.py), or None when it is not enabled."""
    addon = bpy.context.preferences.addons.get(ROOT_PACKAGE)
    return addon.preferences if addon is not None else None


def use_user_caches() -> None:
    """numba's compiled-kernel cache into the extension's user directory, not its install folder:
    `cache=True` writes beside the source, which an extension update replaces and which may be
    read-only. Set before numba is imported (it reads the variable once); the training child
    inherits it. A cache directory the user or a farm set already is kept. (The emulator's and
    NVRTC's kernels go to $NEUVOL_CACHE_DIR or the user's cache folder already: core/backends/nvrtc.py.)"""
    os.environ.setdefault("NUMBA_CACHE_DIR", str(user_dir("numba")))
    numba = sys.modules.get("numba")
    if numba is not None and not numba.config.CACHE_DIR:
        numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
