"""The wheel holds the whole package: every tracked file of core/, addon/ and the kernel and
shader sources the package reads at run time. pyproject.toml lists its packages by hand (the
repository root is the package `neuvol`), so a package left out of that list would silently
drop from the wheel: this test builds one from the working tree and looks."""
from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("core", "addon", "cuda", "cuda_emulator", "glsl")  # what the installed package reads


def tracked(*folders: str) -> list[str]:
    out = subprocess.run(["git", "ls-files", "-z", *folders], cwd=ROOT, capture_output=True, text=True, check=True)
    return [f for f in out.stdout.split("\0") if f]


def test_the_wheel_holds_every_package_and_source(tmp_path):
    tree = tmp_path / "tree"
    for name in tracked(*SHIPPED, "__init__.py", "pyproject.toml", "README.md", "blender_manifest.toml"):
        (tree / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, tree / name)  # a copy: the build writes build/ and egg-info beside the sources
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(tree)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("neuvol-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    wanted = {f"neuvol/{f}" for f in tracked(*SHIPPED) if "__pycache__" not in f} | {"neuvol/__init__.py",
                                                                                    "neuvol/blender_manifest.toml"}
    assert sorted(wanted - names) == []


def test_pyproject_lists_exactly_the_packages_of_the_tree():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"neuvol"} | {"neuvol." + ".".join(Path(f).parent.parts) for f in tracked("core", "addon")
                          if Path(f).name == "__init__.py"}
    assert listed == found
