"""The environments the Blender versions are tested in, created on demand under .venv/release/.

    python tools/release_envs.py [NAME ...]    # create/update (default: all), print their Pythons

An artist's Blender has numpy and nothing of ours: each `blender-X.Y` environment holds only the
PyPI `bpy` module of that version and the numpy Blender ships (plus what `bpy` itself requires,
which Blender bundles too: requests, zstandard, Cython, certifi ...), so the extension must bring
numba, llvmlite and OpenEXR itself (tests/install). `train` is the *Training Python*
docs/blender.md tells users to make: Python 3.11 with torch and numpy only. `dev-blender-X.Y`
runs the development suite tests/blender in the older Blenders (the main .venv has bpy 5.0):
that bpy with the pinned test requirements and neuvol installed editable. Each environment is
rebuilt when its pins change (a stamp file holds them), and reused otherwise.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HOME = ROOT / ".venv" / "release"

BLENDERS = {"4.2": "4.2.23", "4.5": "4.5.17", "5.0": "5.0.1"}
"""Blender series the manifest promises (4.2 LTS and later) -> the PyPI bpy release tested."""

DEV_REQUIREMENTS = ("numpy", "numba", "llvmlite", "constriction", "scipy", "torch", "openexr", "scikit-image", "pytest")
"""What tests/blender needs besides bpy, at the versions requirements.txt pins."""


def _pinned(names: tuple[str, ...]) -> tuple[str, ...]:
    lines = [line.split("#")[0].strip() for line in (ROOT / "requirements.txt").read_text().splitlines()]
    pins = {line.split("==")[0].lower(): line for line in lines if "==" in line}
    return tuple(pins[name] for name in names)


ENVIRONMENTS = {
    **{f"blender-{series}": (f"bpy=={version}", "numpy==1.26.4") for series, version in BLENDERS.items()},
    "train": ("torch==2.13.0", "numpy==1.26.4"),
    **{f"dev-blender-{series}": (f"bpy=={version}", *_pinned(DEV_REQUIREMENTS))
       for series, version in BLENDERS.items() if series != "5.0"},
}
EDITABLE = {name for name in ENVIRONMENTS if name.startswith("dev-")}


def python(name: str) -> Path:
    folder = HOME / name
    return folder / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def ensure(name: str) -> Path:
    """The environment's Python, creating or updating the environment first."""
    if name not in ENVIRONMENTS:
        raise SystemExit(f"release_envs: unknown environment {name!r} (known: {', '.join(ENVIRONMENTS)})")
    folder = HOME / name
    stamp = folder / ".neuvol-stamp"
    want = "\n".join(ENVIRONMENTS[name])
    if python(name).is_file() and stamp.is_file() and stamp.read_text() == want:
        return python(name)
    print(f"release_envs: creating {folder} ({' '.join(ENVIRONMENTS[name])})", file=sys.stderr, flush=True)
    shutil.rmtree(folder, ignore_errors=True)
    base = os.environ.get("PYTHON") or shutil.which("python3.11") or sys.executable
    subprocess.run([base, "-m", "venv", str(folder)], check=True)
    subprocess.run([str(python(name)), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                    *ENVIRONMENTS[name]], check=True)
    if name in EDITABLE:
        subprocess.run([str(python(name)), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                        "--no-deps", "-e", str(ROOT)], check=True)
    stamp.write_text(want)
    return python(name)


def main(argv: list[str]) -> int:
    for name in argv or list(ENVIRONMENTS):
        print(ensure(name))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
