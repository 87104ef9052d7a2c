"""Properties of a neural-volume object (`object.neuvol`).

A neural-volume object is an Empty drawn as a cube; its local cube [-1, 1]^3 is the volume's
normalised box [0, 1]^3 (see `addon/scene/placement.py`), so moving, rotating or scaling it moves the volume.
The asset itself is either the file at `asset_path` (`//` = next to the .blend) or, when embedded,
the bytes in the object's ID property `neuvol_asset` (see `addon/scene/storage.py`).
"""
from __future__ import annotations

import bpy

from ..core.model.config import NetworkConfig
from ..core.pipeline.rd_search import SEARCH_BITS, candidates, shortest_time_limit
from ..core.render.cpu_renderer import MODES
from ..core.train.settings import DEVICES
from ..core.util.choices import items
from ..core.volume.files import DTYPES
from .compat import BLEND_RELATIVE
from .render import viewport
from .render.native_volume import show_frames, sync_render_visibility
from .render.selection import FINAL_RENDERS, NATIVE, NEURAL
from .reporting import notice_once
from .scene.objects import show_original
from .scene.storage import sync_embedding

DTYPE_ITEMS = [(d, d, f"{d} voxels") for d in DTYPES]


def _embed_changed(self, context):
    sync_embedding(self.id_data)


def _final_render_changed(self, context):
    sync_render_visibility(self.id_data)
    if self.final_render == NATIVE:
        try:
            show_frames(context.scene, render=False)
        except Exception as e:  # noqa: BLE001 - an update callback must not raise; say why once
            notice_once(f"native volume frame not shown: {e}")


def _compare_changed(self, context):
    show_original(self.id_data, self.compare_original)


def _redraw(self, context):
    viewport.invalidate()


def _latent_coding_items() -> list[tuple[str, str, str]]:
    """Auto, plain, and the rates the search tries (core/pipeline/rd_search.py), as --latent-bits values."""
    shortest = shortest_time_limit(candidates(NetworkConfig().latent_features))  # the panel trains the default
    items = [("auto", "Auto", f"Search the coded bits per value and the feature count when the time allows "
                              f"(a Time Limit of {shortest:g} s or more), else 2 bits per value; sequences: plain"),
             ("plain", "Plain 8-bit", "8 bits per value without a rate term (asset format 1's grids)")]
    for bits in SEARCH_BITS:
        if bits is not None:
            items.append((f"{bits:g}", f"{bits:g} Bit{'' if bits == 1 else 's'}",
                          f"Trained to {bits:g} coded bits per value: fewer bits buy a finer grid"))
    return items


class NeuvolObjectSettings(bpy.types.PropertyGroup):
    is_neural: bpy.props.BoolProperty(name="Neural Volume", default=False,
                                      description="This Empty carries a neural volume (its box is the volume's)")

    # Where the original came from (what `compress` trains on).
    source_path: bpy.props.StringProperty(name="Source", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                          description="Original volume file (.raw, .npy or .vdb), or the frame "
                                                      "pattern of a sequence (name_####.vdb)")
    source_frames: bpy.props.StringProperty(name="Frames",
                                            description="Source frames of a sequence (A-B[:STEP], comma-separated), "
                                                        "as imported; empty for a single volume")
    source_frame_count: bpy.props.IntProperty(name="Frame Count", default=0, min=0,
                                              description="Number of source frames; 0 for a single volume")
    source_grid: bpy.props.StringProperty(name="Grid", description="VDB grid that is compressed (empty: "
                                                                  "'density', or the only float grid)")
    source_dims: bpy.props.IntVectorProperty(name="Dimensions", size=3, min=1, default=(1, 1, 1),
                                             description="Voxels in x, y, z")
    source_dtype: bpy.props.EnumProperty(name="Type", items=DTYPE_ITEMS, default="uint8",
                                         description="Voxel type of a .raw source")
    original: bpy.props.PointerProperty(name="Original", type=bpy.types.Object,
                                        description="Native Volume object showing the original")
    decoded: bpy.props.PointerProperty(name="Decoded", type=bpy.types.Object,
                                       description="Native Volume object decoded from the asset")
    compare_original: bpy.props.BoolProperty(
        name="Show Original", default=False, update=_compare_changed,
        description="Render and show the original instead of the neural volume, to compare (exactly one "
                    "of the two renders)")

    # The asset.
    asset_path: bpy.props.StringProperty(name="Asset", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                         description="The .nvol file; '//' is the .blend's folder")
    embed: bpy.props.BoolProperty(name="Embed in .blend", default=False, update=_embed_changed,
                                  description="Keep a copy of the asset inside the .blend so it travels alone")

    # Compression settings.
    ratio: bpy.props.FloatProperty(name="Ratio", default=100.0, min=1.0, soft_max=1000.0,
                                   description="Target compression ratio (source voxel bytes / asset bytes)")
    max_bytes: bpy.props.IntProperty(name="Max Bytes", default=0, min=0, subtype="UNSIGNED",
                                     description="Upper bound on the asset size; 0 = no bound")
    time_limit: bpy.props.FloatProperty(name="Time Limit", default=60.0, min=1.0, unit="TIME_ABSOLUTE",
                                        description="Training time in seconds")
    device: bpy.props.EnumProperty(name="Device", default="auto", description="Where training runs", items=items(DEVICES))
    latent_coding: bpy.props.EnumProperty(
        name="Latent Coding", default="auto",
        description="How the latent grid is trained and stored (the CLI's --latent-bits)",
        items=_latent_coding_items())
    keyframe_every: bpy.props.IntProperty(name="Keyframe Every", default=10, min=1,
                                          description="Sequences: a latent grid every K-th source frame and at the "
                                                      "last; fewer keyframes leave more bytes per grid")
    train_every: bpy.props.IntProperty(name="Train Every", default=1, min=1,
                                       description="Sequences: train on every N-th frame and the keyframes; the "
                                                   "frames in between are interpolated")

    # The last training's outcome (shown in the panel; a running job's progress lives in addon/jobs/).
    status: bpy.props.StringProperty(name="Status", description="How the last training ended")
    psnr_db: bpy.props.FloatProperty(name="PSNR", default=0.0, precision=2,
                                     description="Peak signal-to-noise ratio of the saved asset against the source, dB")
    achieved_ratio: bpy.props.FloatProperty(name="Achieved Ratio", default=0.0, precision=1,
                                            description="Source voxel bytes / asset file bytes")
    asset_bytes: bpy.props.IntProperty(name="Asset Bytes", default=0, min=0, description="Size of the asset file")
    original_bytes: bpy.props.FloatProperty(name="Original Bytes", default=0.0, min=0.0,  # may exceed 2^31
                                            description="Voxel bytes of the source (all frames of a sequence)")
    train_seconds: bpy.props.FloatProperty(name="Training Time", default=0.0, description="Seconds of training")

    # Look.
    transfer_function: bpy.props.PointerProperty(name="Transfer Function", type=bpy.types.Texture,
                                                 description="Texture whose color ramp maps density to color and opacity",
                                                 update=_redraw)
    mode: bpy.props.EnumProperty(name="Mode", default="dvr", update=_redraw, items=items(MODES),
                                 description="Direct volume rendering through the transfer function, or the "
                                             "first surface at the iso value")
    density_scale: bpy.props.FloatProperty(name="Density Scale", default=1.0, min=0.0, soft_max=10.0,
                                           description="Multiplies the transfer function's opacity",
                                           update=_redraw)
    step_size: bpy.props.FloatProperty(name="Step", default=0.5, min=0.05, soft_max=4.0,
                                       description="Ray-marching step in voxels", update=_redraw)
    iso_value: bpy.props.FloatProperty(name="Iso Value", default=0.5, min=0.0, max=1.0, update=_redraw,
                                       description="Density (0 = data min, 1 = data max) of the surface in Iso mode")
    shading: bpy.props.BoolProperty(name="Shading", default=False, update=_redraw,
                                    description="Head-light shading in DVR mode")
    show_overlay: bpy.props.BoolProperty(name="Viewport Preview", default=False, update=_redraw,
                                         description="Ray-march the asset in the 3D viewport")

    # Decode/render outputs.
    final_render: bpy.props.EnumProperty(
        name="Final Render", default=NEURAL, update=_final_render_changed, items=items(FINAL_RENDERS),
        description="How renders (F12, animations, blender -b) show this volume")
    decode_resolution: bpy.props.IntVectorProperty(name="Resolution", size=3, min=0, default=(0, 0, 0),
                                                   description="Voxels of the decoded VDB; 0 = the source's")


class NeuvolSceneSettings(bpy.types.PropertyGroup):
    exr_path: bpy.props.StringProperty(name="EXR", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                       description="Also write the neural render (RGBA + depth) here; empty = don't")
    native_cache_mb: bpy.props.IntProperty(
        name="Native Cache", default=2048, min=16, subtype="UNSIGNED",
        description="Most megabytes of decoded frames (Final Render: Native Volume) kept in the neuvol_cache "
                    "folder next to the .blend; the least recently used go first")


CLASSES = (NeuvolObjectSettings, NeuvolSceneSettings)


def register() -> None:
    bpy.types.Object.neuvol = bpy.props.PointerProperty(type=NeuvolObjectSettings)
    bpy.types.Scene.neuvol = bpy.props.PointerProperty(type=NeuvolSceneSettings)


def unregister() -> None:
    del bpy.types.Object.neuvol
    del bpy.types.Scene.neuvol
