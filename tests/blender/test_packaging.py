"""The extension builds with Blender's builder, installs, enables and re-registers cleanly."""
from __future__ import annotations

import subprocess
import zipfile
from pathlib import Path

import pytest

from support.blender import MODULE, ROOT, bpy

pytestmark = pytest.mark.blender


def test_zip_holds_the_extension_and_no_development_files(extension_zip):
    """Every tracked file of the package's code and sources, and nothing of the development tree
    (the manifest's [build] exclusions)."""
    names = zipfile.ZipFile(extension_zip).namelist()
    shipped = subprocess.run(["git", "ls-files", "core", "addon", "cuda", "glsl"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
    assert sorted({"blender_manifest.toml", "__init__.py", *shipped} - set(names)) == []
    for name in names:
        top = name.split("/")[0]
        assert top not in {"tests", "tools", "examples", "benchmarks", "docs", ".venv", ".git", ".ci",
                           "pyproject.toml", "requirements.txt"}, name
        assert "__pycache__" not in name and not name.endswith(".pyc"), name


def test_installed_from_the_zip_and_enabled(addon, extension_zip):
    installed = Path(addon.__file__).resolve().parent
    assert ROOT not in installed.parents and installed != ROOT
    assert (installed / "core" / "volume" / "volume.py").is_file()
    assert MODULE in bpy.context.preferences.addons
    for op in ("import_volume", "compress", "cancel_compress", "render", "decode_to_volume", "check_training_python"):
        getattr(bpy.ops.neuvol, op).get_rna_type()  # KeyError when not registered
    with pytest.raises(KeyError):  # bpy.ops answers any name: only get_rna_type tells
        bpy.ops.neuvol.no_such_operator.get_rna_type()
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
    overlay = sys_module(f"{MODULE}.addon.render.viewport")
    assert overlay._handle is None
    addon_utils.enable(MODULE, default_set=True)
    assert "neuvol" in bpy.types.Object.bl_rna.properties
    assert hasattr(bpy.types, "NEUVOL_OT_compress")
    assert len(bpy.app.handlers.save_pre) == handlers_before
    assert sys_module(f"{MODULE}.addon.render.viewport")._handle is not None


def release_manifest(zip_path):
    import tomllib

    return tomllib.loads(zipfile.ZipFile(zip_path).read("blender_manifest.toml").decode())


def fake_wheel(path: Path) -> Path:
    """A well-formed wheel file (name and dist-info) standing in for a downloaded one."""
    name, version = path.name.split("-")[:2]
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{name}/__init__.py", "")
        z.writestr(f"{name}-{version}.dist-info/METADATA", f"Name: {name}\nVersion: {version}\n")
    return path


def test_release_build_makes_one_zip_per_platform_with_only_its_wheels(builder, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    tags = {"linux-x64": "manylinux_2_27_x86_64.manylinux_2_28_x86_64", "windows-x64": "win_amd64",
            "macos-arm64": "macosx_12_0_arm64"}
    assert set(tags) == set(builder.PLATFORMS)
    for tag in [*tags.values(), "macosx_11_0_x86_64"]:  # plus one that no platform takes
        for requirement in builder.BUNDLED:
            fake_wheel(cache / "{}-{}-cp311-cp311-{}.whl".format(*requirement.split("=="), tag))
    fake_wheel(cache / "numba-0.60.0-cp311-cp311-win_amd64.whl")  # another version: never picked

    built = builder.build(tmp_path / "dist", wheels=True, cache=cache)
    assert [p.name for p in built] == [f"neuvol-0.1.0-{p.replace('-', '_')}.zip" for p in sorted(tags)]
    for zip_path, platform in zip(built, sorted(tags)):
        names = zipfile.ZipFile(zip_path).namelist()
        want = sorted("wheels/{}-{}-cp311-cp311-{}.whl".format(*r.split("=="), tags[platform])
                      for r in builder.BUNDLED)
        assert sorted(n for n in names if n.startswith("wheels/")) == want
        assert "core/cpu_kernels/forward.py" in names and not any(n.startswith(("tests/", ".whl/")) for n in names)
        manifest = release_manifest(zip_path)
        assert manifest["build"]["generated"]["platforms"] == [platform]
        assert sorted(w.removeprefix("./") for w in manifest["build"]["generated"]["wheels"]) == want
    import tomllib

    committed = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert "wheels" not in committed and committed["platforms"] == list(tags)


@pytest.mark.slow
def test_linux_release_zip_bundles_the_pinned_numba_and_llvmlite_wheels(builder, tmp_path):
    """Downloads ~64 MB into .whl/ the first time (pip), then builds and validates offline."""
    (zip_path,) = builder.build(tmp_path, wheels=True, platforms=["linux-x64"])
    assert zip_path.name == "neuvol-0.1.0-linux_x64.zip"
    archive = zipfile.ZipFile(zip_path)
    wheels = [n for n in archive.namelist() if n.startswith("wheels/")]
    assert sorted(n.split("-")[0] + "==" + n.split("-")[1] for n in wheels) == \
        sorted("wheels/" + r for r in builder.BUNDLED)
    assert all("manylinux" in n and n.endswith("x86_64.whl") for n in wheels)
    modules = {}
    for name in wheels:
        with archive.open(name) as fh, zipfile.ZipFile(fh) as wheel:
            modules[name.split("/")[1].split("-")[0]] = wheel.namelist()
    assert "numba/__init__.py" in modules["numba"] and "numba/np/ufunc/parallel.py" in modules["numba"]
    assert any(n.startswith("llvmlite/binding/") and n.endswith(".so") for n in modules["llvmlite"])
    assert release_manifest(zip_path)["build"]["generated"]["platforms"] == ["linux-x64"]
