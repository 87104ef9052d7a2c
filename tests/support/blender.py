"""The real `bpy` module for the Blender tests, and what they share besides fixtures.

Blender's user directory is pointed at a temporary folder before bpy is imported, so nothing is
written to the real user's preferences or extension folders; tests/blender/conftest.py removes it
at the end of the session. Imported as `support.blender` (never `from conftest import`: several
tests' conftest modules share that name).
"""
from __future__ import annotations

import importlib
import os
import sys
import tempfile
from pathlib import Path

import pytest

from neuvol.core import CompressSettings  # the checkout's core: the extension may not be installed yet
from neuvol.core.cli.arguments import compress_argv

from .requirements import require, require_module

USER_DIR = tempfile.mkdtemp(prefix="neuvol-blender-user-")
os.environ.setdefault("BLENDER_USER_RESOURCES", USER_DIR)
# Mesa's llvmpipe (the headless GPU here) compiles the GLSL marcher's unrolled network in ~18 s
# per shader variant with LLVM's optimiser, ~5 s without; the results are the same shader's.
os.environ.setdefault("GALLIVM_PERF", "nopt")

bpy = require_module("bpy", "the Blender tests need the PyPI bpy module")

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "volumes"
REPO = "neuvol_test"
MODULE = f"bl_ext.{REPO}.neuvol"
FAKE_CLI = ROOT / "tests" / "blender" / "fake_cli.py"


def data_file(name: str) -> Path:
    path = DATA / name
    require(path.is_file(), f"shared data {path}")
    return path


def core_module(name: str):
    """The installed extension's own copy of a core submodule."""
    return importlib.import_module(f"{MODULE}.core.{name}")


def fake_training_command(output: str, *extra: str, source: str = "vol.raw") -> list[str]:
    """The stand-in CLI (tests/blender/fake_cli.py) run as the add-on runs the real one, with the arguments
    the add-on would pass for a 1:50, 5 s CPU run (core/cli/arguments.compress_argv)."""
    argv = compress_argv(source, output, CompressSettings(ratio=50.0, time_limit=5.0, device="cpu"), snapshot_every=3.0)
    return [sys.executable, str(FAKE_CLI), *argv, *extra]


def require_openvdb() -> None:
    """For tests that read or write .vdb files in Blender. The PyPI bpy 4.2 wheel has no OpenVDB
    module (Blender 4.2 itself has pyopenvdb): a documented gap of that platform, skipped even in
    CI; anywhere else a missing OpenVDB is a failure in CI."""
    ok, why = importlib.import_module(f"{MODULE}.addon.compat").openvdb_status()
    if not ok and bpy.app.version[:2] == (4, 2):
        pytest.skip("the PyPI bpy 4.2 wheel has no OpenVDB module (docs/blender.md, Blender versions)")
    require(ok, why)


def emitter(name: str, corners, color):
    """An opaque emitting quad in the current scene: an exact colour in Cycles and EEVEE."""
    material = importlib.import_module(f"{MODULE}.addon.compat").node_material(name)
    nodes = material.node_tree.nodes
    for node in list(nodes):
        nodes.remove(node)
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (*color, 1.0)
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(emission.outputs[0], output.inputs["Surface"])
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(corners, [], [(0, 1, 2, 3)])
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj
