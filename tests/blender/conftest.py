"""Fixtures for testing the extension inside the real `bpy` module, headless.

The extension is built with Blender's own builder (tools/build_extension.py), installed with
Blender's extension operator into a throw-away repository and enabled, once per session; every
test then starts from an empty file (`read_homefile`), so tests do not see each other's objects.
Blender's user directory is pointed at a temporary folder before bpy is imported
(`support/blender.py`), so nothing is written to the real user's preferences or extensions.
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

from support.blender import MODULE, REPO, USER_DIR, bpy, data_file
from support.requirements import require_egl, require_module
from support.tools import load_tool


_exit_status = [0]


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(USER_DIR, ignore_errors=True)
    _exit_status[0] = int(exitstatus)


def pytest_unconfigure(config):
    """Leave without C++ global destructors: bpy 4.5.17 can deadlock in one at exit once its GPU
    worker thread ran (seen here: pthread_cond_destroy in GlobalState::~GlobalState). The
    summary is printed by now; the exit status is pytest's."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_exit_status[0])


@pytest.fixture(scope="session")
def builder():
    return load_tool("build_extension")


@pytest.fixture(scope="session")
def extension_zip(builder, tmp_path_factory) -> Path:
    """The development zip: no bundled wheels, since the bpy module's Python has numba already."""
    (zip_path,) = builder.build(tmp_path_factory.mktemp("dist"), wheels=False)
    return zip_path


@pytest.fixture(scope="session")
def addon(extension_zip, tmp_path_factory):
    """The installed, enabled extension's root module (`bl_ext.neuvol_test.neuvol`)."""
    import addon_utils

    repo_dir = tmp_path_factory.mktemp("extensions")
    repos = bpy.context.preferences.extensions.repos
    repo = repos.new(name=REPO, module=REPO, custom_directory=str(repo_dir), source="USER")
    result = bpy.ops.extensions.package_install_files(filepath=str(extension_zip), repo=REPO,
                                                      enable_on_install=True)
    assert result == {"FINISHED"}
    assert MODULE in bpy.context.preferences.addons
    yield sys.modules[MODULE]
    addon_utils.disable(MODULE, default_set=True)
    repos.remove(repo)


@pytest.fixture
def blank(addon):
    """An empty scene with the extension enabled; returns bpy.context."""
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    yield bpy.context
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)






@pytest.fixture(scope="session")
def gpu_ready(addon, tmp_path_factory):
    """Headless bpy has no GPU context until something renders; a 4x4 Workbench frame makes one
    (Mesa's EGL: llvmpipe here). Returns the gpu module."""
    require_egl()
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x = scene.render.resolution_y = 4
    cam = bpy.data.objects.new("c", bpy.data.cameras.new("c"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.filepath = str(tmp_path_factory.mktemp("wb") / "wb.png")
    bpy.ops.render.render(write_still=True)
    import gpu

    return gpu


@pytest.fixture(scope="session")
def fuel_asset(tmp_path_factory) -> Path:
    """A small real asset (fuel 64x33x32, a few seconds of training), saved as .nvol."""
    require_module("torch")
    import numpy as np

    from neuvol.core.asset.format import save_asset
    from neuvol.core import CompressSettings, compress
    from neuvol.core.volume.volume import Volume

    raw = data_file("fuel_64x33x32_uint8.raw")
    data = np.fromfile(raw, dtype=np.uint8).reshape(32, 33, 64)
    result = compress(Volume(data, source=str(raw)), CompressSettings(ratio=4, epochs=1, threads=2))
    path = tmp_path_factory.mktemp("assets") / "fuel.nvol"
    save_asset(result.asset, path)
    return path
