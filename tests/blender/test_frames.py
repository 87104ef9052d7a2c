"""A sequence asset follows the scene frame: the object's time, the overlay restart and the image."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from support.requirements import require_module

from support.blender import MODULE, bpy

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def moving_blob(tmp_path_factory):
    """Two frames (source frames 10 and 14) of a blob moving along x, a few seconds of training."""
    require_module("torch")
    from neuvol.core.asset.format import save_asset
    from neuvol.core import CompressSettings, compress_sequence
    from neuvol.core.volume.sequence import VolumeSequence

    n = 16
    g = (np.arange(n) + 0.5) / n
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    frames = np.stack([np.exp(-((xx - c) ** 2 + (yy - 0.5) ** 2 + (zz - 0.5) ** 2) / 0.01) for c in (0.25, 0.75)])
    seq = VolumeSequence(frames.astype(np.float32), [10, 14], np.diag([0.1, 0.1, 0.1, 1.0]), "blob_####.npy",
                         frame_bytes=[frames[0].nbytes] * 2)
    result = compress_sequence(seq, CompressSettings(epochs=8, keyframe_every=1, threads=2))
    path = tmp_path_factory.mktemp("assets") / "blob.nvol"
    save_asset(result.asset, path)
    return path


def test_scene_frame_picks_the_source_frame_and_restarts_the_preview(blank, moving_blob):
    frames = sys.modules[f"{MODULE}.addon.scene.scene_time"]
    overlay = sys.modules[f"{MODULE}.addon.render.viewport"]
    assert bpy.ops.neuvol.import_volume(filepath=str(moving_blob)) == {"FINISHED"}
    obj = bpy.context.active_object
    scene = blank.scene
    scene.frame_set(12)
    assert frames.object_time(obj) == 12.0
    obj[frames.OFFSET_KEY] = 1.5
    generation = overlay._generation[0]
    scene.frame_set(11)
    assert frames.object_time(obj) == 12.5
    assert overlay._generation[0] > generation  # frame_change_post restarted the previews
    scene.frame_set(40)
    assert frames.object_time(obj) == 14.0  # the last source frame holds


def test_renders_at_two_frames_differ(blank, moving_blob):
    from neuvol.core.render.camera import Camera
    from neuvol.core.evaluation.evaluator import AssetField
    from neuvol.core.render.cpu_renderer import RenderSettings, render
    from neuvol.core.render.transfer import resolve_tf

    frames = sys.modules[f"{MODULE}.addon.scene.scene_time"]
    storage = sys.modules[f"{MODULE}.addon.scene.storage"]
    assert bpy.ops.neuvol.import_volume(filepath=str(moving_blob)) == {"FINISHED"}
    obj = bpy.context.active_object
    asset = storage.load_object_asset(obj)
    box = asset.normalised_to_world()
    centre = (box @ np.array([0.5, 0.5, 0.5, 1.0]))[:3]
    camera = Camera.orbit(0.0, 10.0, 4.0, 40.0, 32, 32, target=centre, far=10.0)
    images = []
    for f in (10, 14):
        blank.scene.frame_set(f)
        field = AssetField(asset, frames.object_time(obj))
        images.append(render(field, camera, resolve_tf("grayscale"), RenderSettings(opacity_scale=8), box).rgba)
    # the blob moved from x = 0.25 to 0.75 of the box (16 voxels): its image moves sideways
    columns = [(im[..., 3].sum(0) * np.arange(32)).sum() / im[..., 3].sum() for im in images]
    assert abs(columns[1] - columns[0]) > 4


def test_render_operator_follows_the_scene_frame(blank, moving_blob):
    from mathutils import Vector

    assert bpy.ops.neuvol.import_volume(filepath=str(moving_blob)) == {"FINISHED"}
    obj = bpy.context.active_object
    obj.neuvol.density_scale = 8.0
    centre = sum((obj.matrix_world @ Vector(c) for c in obj.bound_box), Vector()) / 8
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    blank.scene.collection.objects.link(cam)
    cam.location = centre + Vector((0.0, -4.0, 0.0))
    cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene = blank.scene
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 32, 32, 100
    columns = []
    for f in (10, 14):
        scene.frame_set(f)
        assert bpy.ops.neuvol.render() == {"FINISHED"}
        pixels = np.empty(32 * 32 * 4, dtype=np.float32)
        bpy.data.images["Neural Volume Render"].pixels.foreach_get(pixels)
        alpha = pixels.reshape(32, 32, 4)[..., 3]
        assert alpha.max() > 0.05
        alpha = np.where(alpha > 0.5 * alpha.max(), alpha, 0.0)  # the blob, not the haze around it
        columns.append((alpha.sum(0) * np.arange(32)).sum() / alpha.sum())
    assert abs(columns[1] - columns[0]) > 2  # the blob moved along x between the two frames
