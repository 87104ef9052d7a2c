"""The environments the release install is tested in, created on demand under .venv/release/.

    python tools/release_envs.py [blender-4.2 blender-4.5 blender-5.0 train]   # create/update, print paths

An artist's Blender has numpy and nothing of ours: each `blender-X.Y` environment holds only the
PyPI `bpy` module of that version and the numpy Blender ships (plus what `bpy` itself requires,
which Blender bundles too: requests, zstandard, Cython, certifi ...), so the extension must bring
numba, llvmlite and OpenEXR itself. `train` is the *Training Python* docs/blender.md tells users
to make: Python 3.11 with torch and numpy only. Each environment is rebuilt when its pins change
(a stamp file holds them), and reused otherwise.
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

ENVIRONMENTS = {
    **{f"blender-{series}": (f"bpy=={version}", "numpy==1.26.4") for series, version in BLENDERS.items()},
    "train": ("torch==2.13.0", "numpy==1.26.4"),
}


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
    stamp.write_text(want)
    return python(name)


def main(argv: list[str]) -> int:
    for name in argv or list(ENVIRONMENTS):
        print(ensure(name))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
