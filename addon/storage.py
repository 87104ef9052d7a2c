"""Where a neural volume's asset is kept: a file next to the .blend, and optionally inside it.

The file is referenced by `object.neuvol.asset_path`, relative (`//name.nvol`) whenever the .blend
has been saved. Embedding stores the asset's bytes in the Object's ID property `neuvol_asset`:
Blender keeps `bytes` ID properties as binary strings with an explicit length, so the asset goes
in unchanged (no base64 growth), is saved and reloaded with the object, and travels with it when
the object is appended or linked into another .blend — a Text datablock or a packed Image would
be a separate datablock that can be lost, and packed images are decoded as pictures on load.

Assets trained before the .blend was first saved are written to the extension's user directory;
the `save_pre` handler moves them next to the .blend on the first save and makes the path relative.
"""
from __future__ import annotations

import shutil
import zlib
from pathlib import Path

import bpy

from .package import user_dir

EMBED_KEY = "neuvol_asset"

_cache: dict[str, tuple[tuple, object]] = {}


def forget_cached(obj) -> None:
    """Drop the cached Asset after the file or the embedded copy changed under the same version key."""
    _cache.pop(obj.name, None)


def asset_file(obj) -> Path | None:
    """The asset file the object refers to, as an absolute path, or None."""
    path = obj.neuvol.asset_path
    return Path(bpy.path.abspath(path)) if path else None


def default_asset_path(obj) -> str:
    """Where a newly trained asset goes: `//NAME.nvol` once the .blend is saved, else user data."""
    name = bpy.path.clean_name(obj.name) + ".nvol"
    if bpy.data.filepath:
        return "//" + name
    return str(user_dir("assets") / name)


def embedded_bytes(obj) -> bytes | None:
    data = obj.get(EMBED_KEY)
    return bytes(data) if data is not None else None


def set_embedded(obj, data: bytes | None) -> None:
    """Embed these bytes (or remove the embedded copy when None)."""
    if data is None:
        if EMBED_KEY in obj:
            del obj[EMBED_KEY]
    else:
        obj[EMBED_KEY] = bytes(data)


def sync_embedding(obj) -> None:
    """Make the embedded copy follow the `embed` toggle and the current asset file."""
    path = asset_file(obj)
    if obj.neuvol.embed and path is not None and path.is_file():
        set_embedded(obj, path.read_bytes())
    elif not obj.neuvol.embed:
        set_embedded(obj, None)


def has_asset(obj) -> bool:
    path = asset_file(obj)
    return embedded_bytes(obj) is not None or (path is not None and path.is_file())


def load_object_asset(obj):
    """The object's Asset: the file if it exists, else the embedded copy (cached per version).

    The file wins so that retraining or editing the file shows at once; the embedded copy is what
    makes a .blend that travelled without its files still work.
    """
    from ..core.asset import load_asset_bytes
    from ..core.errors import NeuvolError

    path = asset_file(obj)
    if path is not None and path.is_file():
        stat = path.stat()
        key = ("file", str(path), stat.st_mtime_ns, stat.st_size)
        loader = lambda: load_asset_bytes(path.read_bytes(), name=str(path))  # noqa: E731
    else:
        data = embedded_bytes(obj)
        if data is None:
            where = f" ({path} does not exist)" if path is not None else ""
            raise NeuvolError(f"{obj.name}: no compressed asset yet{where}; run Compress first")
        key = ("embedded", len(data), zlib.crc32(data))
        loader = lambda: load_asset_bytes(data, name=f"{obj.name} (embedded)")  # noqa: E731
    cached = _cache.get(obj.name)
    if cached is not None and cached[0] == key:
        return cached[1]
    asset = loader()
    _cache[obj.name] = (key, asset)
    return asset


@bpy.app.handlers.persistent
def move_assets_next_to_blend(filepath, *_args) -> None:
    """save_pre: assets still in the user directory move next to the .blend being saved."""
    if not filepath:
        return
    blend_dir = Path(filepath).resolve().parent
    cache = user_dir("assets").resolve()
    for obj in bpy.data.objects:
        if not obj.neuvol.is_neural or not obj.neuvol.asset_path:
            continue
        path = Path(bpy.path.abspath(obj.neuvol.asset_path)).resolve()
        if path.parent != cache or not path.is_file():
            continue
        target = blend_dir / path.name
        if target.exists():
            target = blend_dir / f"{path.stem}_{zlib.crc32(path.read_bytes()):08x}{path.suffix}"
        shutil.copy2(path, target)
        obj.neuvol.asset_path = bpy.path.relpath(str(target), start=str(blend_dir))


def register_handlers() -> None:
    if move_assets_next_to_blend not in bpy.app.handlers.save_pre:
        bpy.app.handlers.save_pre.append(move_assets_next_to_blend)


def unregister_handlers() -> None:
    if move_assets_next_to_blend in bpy.app.handlers.save_pre:
        bpy.app.handlers.save_pre.remove(move_assets_next_to_blend)
    _cache.clear()
