"""Where the extension lives: its Python package name inside Blender, its directories and its
preferences.

Inside Blender the package is `bl_ext.<repo>.neuvol`; as a pip install it is `neuvol`. Every
lookup (preferences, user data, the training subprocess) derives from `__package__` so both work.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import time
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


STALE_DAYS = 14
"""Cache entries untouched this long are removed by prune_user_caches (a frame in use is touched
each time it is shown)."""
REGENERABLE = ("native", "training")
"""The cache folders whose contents are made again on demand: decoded native-volume frames
(content-named, decoded again when missing) and the hand-over files of trainings (removed when
their training ends; left over only by a crash). Assets trained before a first save, preview VDBs
and decoded volumes are not: saved files refer to them."""


def prune_user_caches(root: Path, stale_days: float = STALE_DAYS, now: float | None = None) -> int:
    """Remove, from every .blend's cache under `root` (user_dir("blends")), the regenerable entries
    untouched for `stale_days` (files or hand-over folders, by their newest access or change); how
    many. Touches no bpy (it runs on a thread) and never raises: what cannot be removed stays."""
    cutoff = (time.time() if now is None else now) - stale_days * 86400.0
    removed = 0
    for kind in REGENERABLE:
        for entry in root.glob(f"*/{kind}/*"):
            try:
                stats = [entry.stat()] + ([p.stat() for p in entry.rglob("*")] if entry.is_dir() else [])
                if max(max(st.st_atime, st.st_mtime) for st in stats) >= cutoff:
                    continue
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
                removed += 1
            except OSError:
                continue
    return removed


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
