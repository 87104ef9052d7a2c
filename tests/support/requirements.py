"""What a test needs from the machine, and what happens when it is missing.

Here a missing library, data folder or GPU driver stack skips the test with the reason. In CI
(`CI=true`) it fails instead: CI is set up with everything (bpy, Mesa's EGL, NVRTC, torch,
OpenVDB, ../shared/data), so a skip there would be a test that silently stopped testing.
"""
from __future__ import annotations

import importlib
import os

import pytest

CI = os.environ.get("CI", "").lower() == "true"


def require(condition: bool, what: str) -> None:
    """Skip (or, in CI, fail) unless `condition`; `what` says what is missing."""
    if not condition:
        if CI:
            pytest.fail(f"CI=true requires {what}", pytrace=False)
        pytest.skip(what, allow_module_level=True)


def require_module(name: str, why: str = ""):
    """The imported module, else skip (fail in CI) naming it."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        require(False, f"module {name} ({why or exc})")


def require_egl() -> None:
    """Headless bpy draws through EGL (Mesa's software OpenGL here): tools/test.sh installs it."""
    import ctypes.util

    require(ctypes.util.find_library("EGL") is not None,
            "Mesa's EGL for headless GPU drawing (apt install libegl1 libegl-mesa0 libgl1-mesa-dri)")
