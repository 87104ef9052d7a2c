"""Final Render: Native Volume — the frame being rendered (or shown in the viewport) decoded just
in time into a VDB that the object's native Volume object shows, so Cycles and EEVEE light it
like any smoke cache. A farm node needs only the .blend and the asset.

Decoded frames are kept in `neuvol_cache/<blend name>/` next to the .blend (the extension's
cache folder while the file is unsaved, or where that folder cannot be written), named by a
digest of the asset, the time and the resolution — not the object's name, so a rename does not
decode again — so rendering a frame again reuses its file and a retrained asset never does. What
this process decoded stays under the scene's *Native Cache* size: its least recently used files
go first, never the one in use, and never a file another process wrote (farm nodes rendering one
.blend share the folder and would otherwise delete each other's frames mid-render).

Each neural object drives its own decoded object (parented to it): a duplicate (Shift+D copies
the pointer) gets one of its own the first time it shows a frame; the material is found on the
decoded object, so a renamed object keeps it.

Density. The Volume object's local space is the asset's voxel space (one unit per asset voxel,
whatever resolution is decoded) and its density is integrated in object space (`render.space`
'OBJECT'), so the Principled Volume's Density is an extinction per voxel, and it is driven by the
object's Density Scale: a voxel of normalised density d has optical depth d x Density Scale.
The neural render gives that voxel an opacity α = tf(d).a x Density Scale per voxel step
(docs/rendering.md), an optical depth −ln(1 − α) ≈ α for thin media: with the default linear
ramp the two agree for smoke. Scaling the object changes neither.

Blender 5.0 renders a VDB Volume object invisible in a scene without a World (Cycles; 4.2 does
not), so a scene without one gets a black World, which renders as no World does.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ...core.errors import NeuvolError
from ...core.volume.files import write_volume
from ...core.volume.volume import Volume
from .. import jobs
from ..compat import node_material, openvdb_status
from ..jobs.worker import WorkerJob
from ..package import cache_dir
from ..reporting import notice_once
from ..scene.objects import native_volume_object
from ..scene.placement import UNIT_TO_CUBE
from ..scene.scene_time import object_time
from ..scene.storage import load_object_asset
from .compositing import view_layer_of
from .renderer_cache import point_sampler
from .selection import NATIVE, final_objects, neural_objects

CACHE_FOLDER = "neuvol_cache"
WORLD_NAME = "neuvol World"

_digests: dict[int, tuple[object, str]] = {}
_written: set[Path] = set()  # the frames this process decoded: the only ones `trim` may delete


def cache_folder() -> Path:
    """Next to the .blend when it is saved and the folder is writable, else the file's own
    cache folder in the extension's user directory."""
    if bpy.data.filepath:
        blend = Path(bpy.path.abspath(bpy.data.filepath))
        folder = blend.parent / CACHE_FOLDER / bpy.path.clean_name(blend.stem)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if os.access(folder, os.W_OK):
                return folder
        except OSError:
            pass
    return cache_dir("native")


def _digest(asset) -> str:
    cached = _digests.get(id(asset))
    if cached is None or cached[0] is not asset:
        cached = (asset, hashlib.sha1(asset.to_bytes()).hexdigest())
        _digests[id(asset)] = cached
    return cached[1]


def frame_file(asset, time: float | None, dims: tuple[int, int, int]) -> Path:
    """The cache file of the asset's frame at `time` decoded at `dims` (the same content whatever
    object shows it)."""
    key = f"{_digest(asset)}|{dims}|{'still' if time is None else f'{time:.4f}'}"
    return cache_folder() / f"frame_{hashlib.sha1(key.encode()).hexdigest()[:20]}.vdb"


def voxel_index_to_local(dims: tuple[int, int, int], asset_dims: tuple[int, int, int]) -> np.ndarray:
    """A decoded grid's transform into the asset's voxel space: voxel j's centre at (j + .5) N / D."""
    scale = np.asarray(asset_dims, dtype=np.float64) / np.asarray(dims, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = np.diag(scale)
    m[:3, 3] = 0.5 * scale
    return m


def voxel_space_to_cube(asset_dims: tuple[int, int, int]) -> np.ndarray:
    """The Volume object's matrix under its neural Empty: voxel space [0, N] onto the cube."""
    return UNIT_TO_CUBE @ np.diag([*(1.0 / np.asarray(asset_dims, dtype=np.float64)), 1.0])


def decode_dims(obj, asset) -> tuple[int, int, int]:
    res = tuple(obj.neuvol.decode_resolution)
    return res if all(res) else tuple(int(d) for d in asset.dims)


def decode_frame(asset, time: float | None, dims, sampler=None) -> np.ndarray:
    """The asset at `time` decoded at `dims`, normalised (0..1, what a Principled Volume reads):
    numpy only, so a worker thread may run it."""
    from ...core.evaluation.evaluator import decode_normalised  # numba: loaded at the first decode, not at start-up

    return decode_normalised(asset, tuple(dims), time, sampler).astype(np.float32)


def write_frame(path: Path, data: np.ndarray, asset) -> None:
    """Write a decoded frame (atomically); on the main thread (a worker hands it over with
    WorkerJob.on_main: OpenVDB writing on a worker while Blender pushed an undo step segfaulted
    bpy 5.0.1)."""
    write_volume(path, Volume(data, voxel_index_to_local(data.shape[::-1], asset.dims)))
    _written.add(path)


def trim(folder: Path, limit_bytes: int, keep: set[Path], mine: set[Path]) -> int:
    """Delete the least recently used of `mine` (the VDBs this process wrote) until those in the
    folder hold at most `limit_bytes`; how many."""
    files = []
    for p in folder.glob("*.vdb"):
        if p not in mine:
            continue
        try:
            st = p.stat()
        except OSError:
            continue
        files.append((max(st.st_atime, st.st_mtime), st.st_size, p))
    total = sum(size for _, size, _ in files)
    removed = 0
    for _, size, p in sorted(files):
        if total <= limit_bytes:
            break
        if p in keep:
            continue
        try:
            p.unlink()
        except OSError:
            continue
        total -= size
        removed += 1
    return removed


def ensure_world(scene) -> bool:
    """Give a scene without a World a black one (see the module docstring); True when it did."""
    if scene.world is not None:
        return False
    world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
    world.color = (0.0, 0.0, 0.0)
    scene.world = world
    notice_once(f"scene {scene.name!r} had no World: added a black one ({WORLD_NAME!r}), without which "
                f"Blender 5.0 renders VDB volumes invisible")
    return True


def volume_material(obj, decoded):
    """The decoded object's material (made on first use): a Principled Volume whose Density
    follows the object's Density Scale (a driver with a plain expression, so it needs no Python
    on a farm)."""
    material = next((m for m in decoded.data.materials if m is not None and m.node_tree is not None
                     and any(n.bl_idname == "ShaderNodeVolumePrincipled" for n in m.node_tree.nodes)), None)
    if material is None:
        name = f"{obj.name} decoded"
        material = node_material(name)
        nodes = material.node_tree.nodes
        for node in list(nodes):
            nodes.remove(node)
        shader = nodes.new("ShaderNodeVolumePrincipled")
        output = nodes.new("ShaderNodeOutputMaterial")
        material.node_tree.links.new(shader.outputs["Volume"], output.inputs["Volume"])
    shader = next(n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeVolumePrincipled")
    density = shader.inputs["Density"]
    path = f'nodes["{shader.name}"].inputs[{list(shader.inputs).index(density)}].default_value'
    tree = material.node_tree
    if tree.animation_data is None or not any(d.data_path == path for d in tree.animation_data.drivers):
        fcurve = tree.driver_add(path)
        var = fcurve.driver.variables.new()
        var.name, var.type = "scale", "SINGLE_PROP"
        var.targets[0].id_type = "OBJECT"
        var.targets[0].data_path = "neuvol.density_scale"
        fcurve.driver.type, fcurve.driver.expression = "SCRIPTED", "scale"
    fcurve = next(d for d in tree.animation_data.drivers if d.data_path == path)
    fcurve.driver.variables["scale"].targets[0].id = obj
    return material


def show_file(obj, path: str, asset_dims):
    """The object's native Volume object (made on first use, or when the artist deleted it), now
    reading `path`, in the asset's voxel space under the Empty, density per voxel."""
    stored = path
    if bpy.data.filepath:
        try:
            stored = bpy.path.relpath(path)
        except ValueError:  # another drive on Windows
            pass
    decoded = obj.neuvol.decoded
    if decoded is None or decoded.type != "VOLUME" or not decoded.users_collection or decoded.parent != obj:
        decoded = native_volume_object(bpy.context, f"{obj.name} decoded", stored, obj, in_unit_box=True)
        obj.neuvol.decoded = decoded  # a duplicate's pointer still named its original's: it gets its own
    if decoded.data.filepath != stored:
        decoded.data.filepath = stored
    decoded.matrix_basis = Matrix(voxel_space_to_cube(asset_dims).tolist())
    decoded.data.render.space = "OBJECT"
    material = volume_material(obj, decoded)
    if material.name not in decoded.data.materials:
        decoded.data.materials.clear()
        decoded.data.materials.append(material)
    sync_render_visibility(obj)
    return decoded


def sync_render_visibility(obj) -> None:
    """The decoded Volume object renders when the object's Final Render is Native Volume, and
    only then (else the neural render and it would both show)."""
    decoded = obj.neuvol.decoded
    if decoded is not None:
        hidden = obj.neuvol.final_render != "native"
        if decoded.hide_render != hidden:
            decoded.hide_render = hidden


AHEAD = 3
"""Frames decoded ahead of the playhead while the animation plays in the UI, one background job
at a time, so playback finds them decoded."""


def _decode_job(scene, obj, asset, time, dims, path: Path, show: bool = True, playing: bool = False) -> jobs.Job:
    """Decode one frame on a worker thread; its finish shows it (`show`: the frame asked for, not
    one decoded ahead) and keeps the cache under its bound, then, when started during playback,
    decodes the next frame ahead (at most AHEAD past the playhead, so it ends soon after playback)."""
    sampler = point_sampler(asset)  # chosen here, on the main thread: it follows the Render Device
    limit = scene.neuvol.native_cache_mb * 2**20

    def work(job):
        try:
            job.on_main(write_frame)(path, decode_frame(asset, time, dims, sampler), asset)
        finally:
            sampler.close()

    def finish(job, current) -> str:
        if current is not None and show:
            _show_decoded(current, path, asset, limit)
        if current is not None:
            decode_ahead(bpy.context.scene, current, playing)
        return f"{job.label}: native volume frame decoded into {path.name}"

    return jobs.Job("Decoding", obj.name, WorkerJob(work), finish=finish, object_uid=obj.session_uid)


def _playing() -> bool:
    screen = bpy.context.screen
    return screen is not None and screen.is_animation_playing


def decode_ahead(scene, obj, playing: bool) -> bool:
    """While the animation plays: start decoding the first of the next AHEAD frames not decoded
    yet, unless the object is decoding already; whether a job started."""
    if not playing or jobs.job_of(obj, "Decoding") is not None:
        return False
    asset = load_object_asset(obj)
    if len(asset.keyframes) == 1:
        return False
    dims = decode_dims(obj, asset)
    for k in range(1, AHEAD + 1):
        time = object_time(obj, scene, ahead=k)
        path = frame_file(asset, time, dims)
        if not path.is_file():
            jobs.start(_decode_job(scene, obj, asset, time, dims, path, show=False, playing=True))
            return True
    return False


def show_frame(scene, obj, wait: bool = True, playing: bool = False) -> Path | None:
    """Show the object's frame at the scene's current frame: at once when it is decoded already;
    else decoded here (`wait`: renders and scripts) or by a background job that shows it when done
    (the viewport: the UI never stalls, the neural preview shows meanwhile); the file, or None
    while its job runs. `playing`: the animation plays, so frames ahead are decoded too."""
    asset = load_object_asset(obj)
    time = object_time(obj, scene)
    dims = decode_dims(obj, asset)
    path = frame_file(asset, time, dims)
    if path.is_file():
        os.utime(path)  # most recently used
    elif not wait:
        if jobs.job_of(obj, "Decoding") is None:
            jobs.start(_decode_job(scene, obj, asset, time, dims, path, playing=playing))
        return None
    else:
        sampler = point_sampler(asset)
        try:
            write_frame(path, decode_frame(asset, time, dims, sampler), asset)
        finally:
            sampler.close()
    if not wait:
        decode_ahead(scene, obj, playing)
    _show_decoded(obj, path, asset, scene.neuvol.native_cache_mb * 2**20)
    return path


def _show_decoded(obj, path: Path, asset, limit_bytes: int) -> None:
    """The object's decoded object shows this one frame's file; the cache stays under its bound."""
    show_file(obj, str(path), asset.dims)
    if obj.neuvol.decoded.data.is_sequence:
        obj.neuvol.decoded.data.is_sequence = False
    trim(path.parent, limit_bytes, {path}, _written)


def show_frames(scene, render: bool) -> int:
    """Every native-volume object of the scene at its current frame (for a render: those the
    rendered view layer shows); how many."""
    if render:
        objects = neural_objects(scene, view_layer_of(scene), NATIVE)
    else:
        objects = [o for o in final_objects(scene, NATIVE) if o.library is None]
    if not objects:
        return 0
    ok, why = openvdb_status()
    if not ok:
        raise NeuvolError(f"{why}: Final Render Native Volume writes .vdb files")
    ensure_world(scene)
    failures = []
    for obj in objects:  # each on its own: one broken asset does not keep the others' frames
        try:
            show_frame(scene, obj, wait=render or bpy.app.background, playing=not render and _playing())
        except Exception as e:  # noqa: BLE001 - collected and raised below
            reason = str(e) if isinstance(e, NeuvolError) else f"{type(e).__name__}: {e}"
            failures.append(f"native volume of {obj.name!r} not shown: {reason}")
    if failures:
        raise FramesFailed(failures)
    return len(objects)


class FramesFailed(NeuvolError):
    """Some objects' frames could not be shown: one message per object."""

    def __init__(self, messages: list[str]):
        super().__init__("; ".join(messages))
        self.messages = messages
