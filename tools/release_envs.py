"""The environments the Blender versions are tested in, created on demand under .venv/release/.

    python tools/release_envs.py [NAME ...]    # create/update (default: all), print their Pythons

An artist's Blender has numpy and nothing of ours: each `blender-X.Y` environment holds only the
PyPI `bpy` module of that version and the numpy Blender ships (plus what `bpy` itself requires,
which Blender bundles too: requests, zstandard, Cython, certifi ...), so the extension must bring
numba, llvmlite and OpenEXR itself (tests/install). `train` is the *Training Python*
docs/blender.md tells users to make: Python 3.11 with torch and numpy only. `dev-blender-X.Y`
runs the development suite tests/blender in the older Blenders (the main .venv has bpy 5.0):
it holds only that bpy and numpy, and borrows everything else (torch, numba, pytest, neuvol
editable ...) from the main .venv through a .pth file that adds its site-packages *after* its
own, so its bpy shadows the main one's. A full copy of the test requirements per Blender cost
1.7 GB each and filled CI's disk. Each environment is rebuilt when its pins change (a stamp
file holds them), and reused otherwise.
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

MAIN = ROOT / ".venv"
"""The development environment (tools/bootstrap.sh) the dev-blender environments borrow from."""


def _numpy_pin() -> str:
    lines = [line.split("#")[0].strip() for line in (ROOT / "requirements.txt").read_text().splitlines()]
    return next(line for line in lines if line.lower().startswith("numpy=="))


ENVIRONMENTS = {
    **{f"blender-{series}": (f"bpy=={version}", "numpy==1.26.4") for series, version in BLENDERS.items()},
    "train": ("torch==2.13.0", "numpy==1.26.4"),
    **{f"dev-blender-{series}": (f"bpy=={version}", _numpy_pin())
       for series, version in BLENDERS.items() if series != "5.0"},
}
BORROWING = {name for name in ENVIRONMENTS if name.startswith("dev-")}


def _site_packages(python_exe: Path) -> str:
    return subprocess.run([str(python_exe), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()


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
    if name in BORROWING:
        main_python = MAIN / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
        if not main_python.is_file():
            raise SystemExit(f"release_envs: {name} borrows from {MAIN}, which does not exist: run tools/bootstrap.sh")
        borrowed = _site_packages(main_python)
        want += f"\nborrows {borrowed}"
    if python(name).is_file() and stamp.is_file() and stamp.read_text() == want:
        return python(name)
    print(f"release_envs: creating {folder} ({' '.join(ENVIRONMENTS[name])})", file=sys.stderr, flush=True)
    shutil.rmtree(folder, ignore_errors=True)
    base = os.environ.get("PYTHON") or shutil.which("python3.11") or sys.executable
    subprocess.run([base, "-m", "venv", str(folder)], check=True)
    # No wheel cache: the bpy wheels alone are ~0.3 GB a Blender, and CI's disk is not ours.
    subprocess.run([str(python(name)), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                    "--no-cache-dir", *ENVIRONMENTS[name]], check=True)
    if name in BORROWING:
        # addsitedir (not a bare path line) so the main environment's own .pth files, the
        # editable neuvol among them, are processed too; it appends, so ours stay first.
        own = Path(_site_packages(python(name)))
        (own / "zz-neuvol-borrow.pth").write_text(f"import site; site.addsitedir({borrowed!r})\n")
    stamp.write_text(want)
    return python(name)


def main(argv: list[str]) -> int:
    for name in argv or list(ENVIRONMENTS):
        print(ensure(name))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
