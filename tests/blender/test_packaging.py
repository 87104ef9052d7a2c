"""The extension builds with Blender's builder, installs, enables and re-registers cleanly."""
from __future__ import annotations

import zipfile
from pathlib import Path

import pytest

from conftest import MODULE, ROOT, bpy

pytestmark = pytest.mark.blender


def test_zip_holds_the_extension_and_no_development_files(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    assert {"blender_manifest.toml", "__init__.py", "addon/__init__.py", "core/asset.py"} <= set(names)
    for name in names:
        top = name.split("/")[0]
        assert top not in {"tests", "tools", "examples", "benchmarks", "docs", ".venv", ".git", ".ci",
                           "pyproject.toml", "requirements.txt"}, name
        assert "__pycache__" not in name and not name.endswith(".pyc"), name


def test_installed_from_the_zip_and_enabled(addon, extension_zip):
    installed = Path(addon.__file__).resolve().parent
    assert ROOT not in installed.parents and installed != ROOT
    assert (installed / "core" / "volume.py").is_file()
    assert MODULE in bpy.context.preferences.addons
    for op in ("import_volume", "compress", "render", "decode_to_volume"):
        assert hasattr(bpy.ops.neuvol, op)
    assert "neuvol" in bpy.types.Object.bl_rna.properties


def test_user_directory_is_the_extensions_own(addon):
    from_addon = sys_module(f"{MODULE}.addon.package").user_dir("cache")
    assert Path(bpy.utils.extension_path_user(MODULE)) in from_addon.parents
    assert from_addon.is_dir()


def sys_module(name):
    import sys

    return sys.modules[name]


def test_disable_and_enable_again_leave_nothing_behind(addon):
    import addon_utils

    handlers_before = len(bpy.app.handlers.save_pre)
    addon_utils.disable(MODULE, default_set=True)
    assert "neuvol" not in bpy.types.Object.bl_rna.properties
    assert not hasattr(bpy.types, "NEUVOL_OT_compress")
    assert len(bpy.app.handlers.save_pre) == handlers_before - 1
    overlay = sys_module(f"{MODULE}.addon.overlay")
    assert overlay._handle is None
    addon_utils.enable(MODULE, default_set=True)
    assert "neuvol" in bpy.types.Object.bl_rna.properties
    assert hasattr(bpy.types, "NEUVOL_OT_compress")
    assert len(bpy.app.handlers.save_pre) == handlers_before
    assert sys_module(f"{MODULE}.addon.overlay")._handle is not None
