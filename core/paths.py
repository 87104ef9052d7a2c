"""Where the package's sources that are not Python live: the CUDA kernels (`cuda/`, compiled by
NVRTC or, for the emulated device, by a C++ compiler against `cuda_emulator/`) and the GLSL
shaders (`glsl/`, compiled by Blender's `gpu` module). The package root is the repository root
in a checkout and the extension's folder in Blender, so every module finds them from here."""
from __future__ import annotations

from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
CUDA_DIR = PACKAGE_ROOT / "cuda"
EMULATOR_DIR = PACKAGE_ROOT / "cuda_emulator"
GLSL_DIR = PACKAGE_ROOT / "glsl"
