"""Add-on preferences: which Python trains (it needs PyTorch), the training device, and where
neural volumes are rendered (core/backend.py's rule: CUDA when usable, else the CPU)."""
from __future__ import annotations

import sys

import bpy

from .package import ROOT_PACKAGE
from .training import python_has_torch

TORCH_HINT = ("Training needs PyTorch: install it into a Python 3.11 (pip install torch) and set "
              "'Training Python' to that interpreter")

_torch_cache: dict[str, bool] = {}


class NeuvolPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    python_path: bpy.props.StringProperty(
        name="Training Python",
        description="Python interpreter with PyTorch that runs training; empty: Blender's own Python "
                    "when it has torch",
        subtype="FILE_PATH",
    )
    device: bpy.props.EnumProperty(
        name="Device",
        items=[("auto", "Auto", "CUDA when available, else CPU"),
               ("cpu", "CPU", "Train on the CPU"),
               ("cuda", "CUDA", "Train on the GPU")],
        default="auto",
    )
    render_device: bpy.props.EnumProperty(
        name="Render Device",
        description="Where the viewport preview, Render Neural Volume and Decode to Volume evaluate the network",
        items=[("auto", "Auto", "The CUDA ray marcher when an NVIDIA GPU and cuda-python are available, else CPU"),
               ("cpu", "CPU", "Always the CPU renderer"),
               ("cuda", "CUDA", "The CUDA ray marcher; an error when it is not available")],
        default="auto",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "python_path")
        layout.prop(self, "device")
        layout.prop(self, "render_device")
        if training_python() is None:
            layout.label(text=TORCH_HINT, icon="INFO")


def preferences() -> NeuvolPreferences | None:
    addon = bpy.context.preferences.addons.get(ROOT_PACKAGE)
    return addon.preferences if addon is not None else None


def render_device() -> str:
    prefs = preferences()
    return prefs.render_device if prefs is not None else "auto"


def training_python() -> str | None:
    """The interpreter that trains: the configured one, else Blender's own if it has torch."""
    prefs = preferences()
    configured = bpy.path.abspath(prefs.python_path) if prefs is not None and prefs.python_path else ""
    candidate = configured or sys.executable
    if candidate not in _torch_cache:
        _torch_cache[candidate] = python_has_torch(candidate)
    return candidate if _torch_cache[candidate] else None


CLASSES = (NeuvolPreferences,)
