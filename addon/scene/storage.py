"""Where a neural volume's files are: its asset (a file next to the .blend, optionally also inside
it) and its source, and keeping those paths right when files move.

The paths are `object.neuvol.asset_path` and `source_path`, relative (`//name.nvol`) whenever the
.blend has been saved, as Blender stores its own file paths. Blender remaps its own relative
paths on Save As and Append and resolves a linked object's against its library; it does not
know ours, so this module does the same for them:
- resolving: against the object's library when it is linked (`bpy.path.abspath(library=)`);
  when nothing is found there, the absolute path last recorded (`neuvol_paths`, an ID property
  that travels with the object: it finds the files of an object appended in 4.2, whose
  Blender has no append handler);
- Save As (`save_pre`/`save_post`): relative paths are rewritten for the new folder (a first
  save makes them relative); after Save Copy, which keeps the open file where it was, or a
  failed save (`save_post_fail`) they are put back exactly;
- Append (`blend_import_post`, Blender 4.5+): an appended object's relative paths are rewritten
  from its source .blend's folder to this one's;
- File › External Data: *Find Missing Neural Volume Files* and *Report Missing Neural Volume
  Files* do for these paths what Blender's own entries do for images and caches.

Embedding stores the asset's bytes in the Object's ID property `neuvol_asset`: Blender keeps
`bytes` ID properties as binary strings with an explicit length, so the asset goes in unchanged
(no base64 growth), is saved and reloaded with the object, and travels with it when the object
is appended or linked. Assets trained before the .blend was first saved are written to the
file's own cache folder; the first save moves them next to the .blend.
"""
from __future__ import annotations

import fnmatch
import os
import re
import shutil
import zlib
from pathlib import Path

import bpy

from ...core.asset.format import load_asset_bytes
from ...core.errors import NeuvolError
from ...core.volume.sequence import is_sequence, parse_pattern
from ..package import cache_dir, renew_unsaved_key
from .objects import is_neural

EMBED_KEY = "neuvol_asset"
EMBED_MAX_KB = 4096
"""Assets up to this size (KiB) are embedded when first trained (the preference's default): a
typical asset is ~100 KB, and an embedded one makes the .blend enough for a farm."""
PATHS_KEY = "neuvol_paths"
PATH_PROPS = ("asset_path", "source_path")

_cache: dict[int, tuple[tuple, object]] = {}


# ---------------------------------------------------------------------------------- paths


def _exists(path: Path, text: str) -> bool:
    if not is_sequence(text):
        return path.exists()
    try:
        return bool(parse_pattern(path).matches())
    except NeuvolError:
        return False


def _library(obj):
    """The library `//` paths of `obj` are relative to: its own when linked, its reference's when
    it is a library override, else None (this .blend)."""
    if obj.library is not None:
        return obj.library
    override = obj.override_library
    return override.reference.library if override is not None and override.reference is not None else None


def resolve(obj, prop: str) -> Path | None:
    """The absolute path of `obj.neuvol.<prop>` (a file or a frame pattern), or None when unset."""
    text = getattr(obj.neuvol, prop)
    if not text:
        return None
    path = Path(os.path.normpath(bpy.path.abspath(text, library=_library(obj))))
    if not _exists(path, text):
        recorded = (obj.get(PATHS_KEY) or {}).get(prop)
        if recorded and _exists(Path(recorded), recorded):
            return Path(recorded)
    return path


def set_path(obj, prop: str, absolute: str | os.PathLike) -> None:
    """Store a path the way Blender stores its own: relative to the saved .blend (same drive),
    and record the absolute one for `resolve`."""
    absolute = os.path.normpath(os.path.abspath(str(absolute)))
    text = absolute
    if bpy.data.filepath:
        try:
            text = bpy.path.relpath(absolute)
        except ValueError:  # another drive on Windows
            pass
    setattr(obj.neuvol, prop, text)
    recorded = dict(obj.get(PATHS_KEY) or {})
    recorded[prop] = absolute
    obj[PATHS_KEY] = recorded


def _rebase(obj, old_dir: str, new_dir: str) -> None:
    """Relative paths that pointed into `old_dir`'s neighbourhood point at the same files from `new_dir`."""
    for prop in PATH_PROPS:
        text = getattr(obj.neuvol, prop)
        if not text.startswith("//"):
            continue
        absolute = os.path.normpath(os.path.join(old_dir, text[2:]))
        try:
            setattr(obj.neuvol, prop, "//" + os.path.relpath(absolute, new_dir).replace(os.sep, "/"))
        except ValueError:  # another drive on Windows: keep it absolute
            setattr(obj.neuvol, prop, absolute)


def _local_neural_objects():
    return [o for o in bpy.data.objects if o.library is None and is_neural(o)]


def asset_file(obj) -> Path | None:
    """The asset file the object refers to, as an absolute path, or None."""
    return resolve(obj, "asset_path")


def default_asset_path(obj) -> str:
    """Where a newly trained asset goes: `//NAME.nvol` once the .blend is saved, else the file's cache."""
    name = bpy.path.clean_name(obj.name) + ".nvol"
    if bpy.data.filepath:
        return "//" + name
    return str(cache_dir("assets") / name)


def retrain_path(path: Path) -> Path:
    """Where training the asset at `path` writes: `path` while no file is there, else the first free
    NAME.N.nvol beside it (N = 2, 3, ...). A model is never trained over, so Ctrl+Z, which puts the
    object's path and embedded copy back, finds the previous one, file and embedded copy alike."""
    if not path.exists():
        return path
    stem = re.sub(r"\.\d+$", "", path.stem)
    n = 2
    while (candidate := path.with_name(f"{stem}.{n}{path.suffix}")).exists():
        n += 1
    return candidate


# ------------------------------------------------------------------------------ the asset


def forget_cached(obj) -> None:
    """Drop the cached Asset after the file or the embedded copy changed under the same version key."""
    _cache.pop(obj.session_uid, None)


def embedded_bytes(obj) -> bytes | None:
    data = obj.get(EMBED_KEY)
    return bytes(data) if data is not None else None


def set_embedded(obj, data: bytes | None) -> None:
    """Embed these bytes (or remove the embedded copy when None).

    The old copy is removed first: assigning bytes to an existing bytes ID property copies them
    only up to the first NUL byte (seen in bpy 5.0.1: b"NVOL\\x00..." came back as b"NVOL"),
    while a new property keeps its length."""
    if EMBED_KEY in obj:
        del obj[EMBED_KEY]
    if data is not None:
        obj[EMBED_KEY] = bytes(data)


def sync_embedding(obj) -> None:
    """Make the embedded copy follow the `embed` toggle and the current asset file."""
    path = asset_file(obj)
    if obj.neuvol.embed and path is not None and path.is_file():
        set_embedded(obj, path.read_bytes())
    elif not obj.neuvol.embed:
        set_embedded(obj, None)


def expects_asset(obj) -> bool:
    """Whether the object was given an asset (a path or an embedded copy): one that then cannot
    be loaded is an error to report, not an object to skip."""
    return bool(obj.neuvol.asset_path) or embedded_bytes(obj) is not None


def has_asset(obj) -> bool:
    path = asset_file(obj)
    return embedded_bytes(obj) is not None or (path is not None and path.is_file())


def asset_version(obj) -> tuple:
    """What identifies the asset's current content (file stat or embedded checksum), for caches
    and the preview: a retrained asset has another version."""
    path = asset_file(obj)
    if path is not None and path.is_file():
        stat = path.stat()
        return ("file", str(path), stat.st_mtime_ns, stat.st_size)
    data = embedded_bytes(obj)
    return ("embedded", len(data), zlib.crc32(data)) if data is not None else ("none",)


def load_object_asset(obj):
    """The object's Asset: the file if it exists, else the embedded copy (cached per version).

    The file wins so that retraining or editing the file shows at once; the embedded copy is what
    makes a .blend that travelled without its files still work.
    """
    key = asset_version(obj)
    cached = _cache.get(obj.session_uid)
    if cached is not None and cached[0] == key:
        return cached[1]
    if key[0] == "file":
        path = Path(key[1])
        asset = load_asset_bytes(path.read_bytes(), name=str(path))
    elif key[0] == "embedded":
        asset = load_asset_bytes(embedded_bytes(obj), name=f"{obj.name} (embedded)")
    else:
        path = asset_file(obj)
        where = f" ({path} does not exist)" if path is not None else ""
        raise NeuvolError(f"{obj.name}: no compressed asset yet{where}; run Compress first")
    _cache[obj.session_uid] = (key, asset)
    return asset



def pack_assets() -> tuple[int, int]:
    """Embed every local neural object's asset, whatever its size (what Pack Resources does for
    Blender's own files, and what saving does under Automatically Pack Resources); (packed, not
    found): an object whose file is missing keeps what it has."""
    packed = missing = 0
    for obj in _local_neural_objects():
        path = asset_file(obj)
        if path is None or not path.is_file():
            if path is not None and embedded_bytes(obj) is None:
                missing += 1
            continue
        if not obj.neuvol.embed:
            obj.neuvol.embed = True  # its update embeds the file's bytes
        else:
            sync_embedding(obj)
        packed += 1
    return packed, missing

# ------------------------------------------------------------------------------- handlers


def move_assets_next_to_blend(filepath: str) -> None:
    """Assets still in the unsaved file's cache move next to the .blend being saved."""
    blend_dir = Path(filepath).resolve().parent
    cache = cache_dir("assets").resolve()
    for obj in _local_neural_objects():
        path = asset_file(obj)
        if path is None or path.resolve().parent != cache or not path.is_file():
            continue
        target = blend_dir / path.name
        if target.exists():
            target = blend_dir / f"{path.stem}_{zlib.crc32(path.read_bytes()):08x}{path.suffix}"
        shutil.copy2(path, target)
        obj.neuvol.asset_path = bpy.path.relpath(str(target), start=str(blend_dir))
        recorded = dict(obj.get(PATHS_KEY) or {})
        recorded["asset_path"] = str(target)
        obj[PATHS_KEY] = recorded


_before_save: dict = {}  # (object session_uid, property) -> text, while a save is under way


def _snapshot() -> dict:
    return {(obj.session_uid, prop): (getattr(obj.neuvol, prop), dict(obj.get(PATHS_KEY) or {}))
            for obj in _local_neural_objects() for prop in PATH_PROPS}


def _restore(snapshot: dict) -> None:
    for obj in _local_neural_objects():
        for prop in PATH_PROPS:
            if (obj.session_uid, prop) in snapshot:
                text, recorded = snapshot[obj.session_uid, prop]
                setattr(obj.neuvol, prop, text)
                obj[PATHS_KEY] = recorded


@bpy.app.handlers.persistent
def on_save_pre(filepath, *_args) -> None:
    """Save As / Save Copy: relative paths are written for the new file's folder (made relative
    on a first save, as Blender does with its own), assets trained before it move next to it."""
    if not filepath:
        return
    _before_save.clear()
    _before_save.update(_snapshot())
    old = bpy.data.filepath
    new_dir = os.path.dirname(os.path.abspath(filepath))
    if bpy.data.use_autopack:  # File > External Data > Automatically Pack Resources
        pack_assets()
    move_assets_next_to_blend(filepath)
    for obj in _local_neural_objects():
        if old and os.path.dirname(os.path.abspath(old)) != new_dir:
            _rebase(obj, os.path.dirname(os.path.abspath(old)), new_dir)
        elif not old:
            _make_relative(obj, new_dir)


@bpy.app.handlers.persistent
def on_save_post(filepath, *_args) -> None:
    """Save Copy leaves the open file where it was: its paths are put back exactly."""
    if os.path.abspath(bpy.data.filepath or ".") != os.path.abspath(filepath) and _before_save:
        _restore(_before_save)
    _before_save.clear()


@bpy.app.handlers.persistent
def on_save_post_fail(*_args) -> None:
    """A save that failed (an unwritable folder, a full disk) changes nothing."""
    _restore(_before_save)
    _before_save.clear()


def _make_relative(obj, blend_dir: str) -> None:
    for prop in PATH_PROPS:
        text = getattr(obj.neuvol, prop)
        if text and not text.startswith("//") and os.path.isabs(text):
            try:
                setattr(obj.neuvol, prop, "//" + os.path.relpath(text, blend_dir).replace(os.sep, "/"))
            except ValueError:  # another drive on Windows
                pass


@bpy.app.handlers.persistent
def on_import_post(context, *_args) -> None:
    """Append (4.5+): an appended object's relative paths were relative to its source .blend."""
    if not bpy.data.filepath:
        return
    here = os.path.dirname(os.path.abspath(bpy.data.filepath))
    for item in context.import_items:
        obj, library = item.id, item.source_library
        if (library is None or not isinstance(obj, bpy.types.Object) or obj.library is not None
                or item.append_action == "REUSE_LOCAL" or not is_neural(obj)):
            continue
        # An indirectly used library's path is relative to the library that uses it.
        source = bpy.path.abspath(library.filepath, library=library.parent)
        source_dir = os.path.dirname(os.path.abspath(source))
        if source_dir != here:
            _rebase(obj, source_dir, here)


@bpy.app.handlers.persistent
def on_load_post(*_args) -> None:
    renew_unsaved_key()
    _cache.clear()


HANDLERS = (("save_pre", on_save_pre), ("save_post", on_save_post), ("save_post_fail", on_save_post_fail),
            ("load_post", on_load_post)) + (
    (("blend_import_post", on_import_post),) if hasattr(bpy.app.handlers, "blend_import_post") else ())  # 4.5+


def unregister() -> None:
    _cache.clear()


# ------------------------------------------------------------------------- missing files


def missing_files() -> list[tuple[object, str, Path]]:
    """(object, property, path) of every neural object's asset or source that is not there
    (an asset that is embedded is not missing)."""
    found = []
    for obj in [o for o in bpy.data.objects if is_neural(o)]:
        for prop in PATH_PROPS:
            path = resolve(obj, prop)
            if path is None or _exists(path, getattr(obj.neuvol, prop)):
                continue
            if prop == "asset_path" and embedded_bytes(obj) is not None:
                continue
            found.append((obj, prop, path))
    return found


def find_missing(directory: str) -> tuple[int, int]:
    """Look for each missing file by name under `directory` (recursively), as Blender's Find
    Missing Files does; a frame pattern is found where a folder holds one of its frames.
    Returns (found, still missing)."""
    wanted = [(obj, prop, path) for obj, prop, path in missing_files() if obj.library is None]
    found = 0
    for obj, prop, path in wanted:
        candidate = _search(directory, path.name, is_sequence(getattr(obj.neuvol, prop)))
        if candidate is not None:
            set_path(obj, prop, candidate)
            found += 1
    return found, len(wanted) - found


def _search(directory: str, name: str, pattern: bool) -> str | None:
    frame = name.replace("#", "[0-9]")
    for folder, dirs, files in os.walk(directory):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        if (any(fnmatch.fnmatchcase(f, frame) for f in files) if pattern else name in files):
            return os.path.join(folder, name)
    return None
