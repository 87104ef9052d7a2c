"""Build the neuvol Blender extension zip with Blender's own builder, then validate it.

    python tools/build_extension.py --output-dir DIR [--blender PATH]

Blender's builder is either `blender --command extension build` or the `blender_ext.py` script
that the PyPI `bpy` wheel ships (the same code, run by any Python). Using it rather than our own
zip code means the manifest's `[build]` exclusions and Blender's validation are the ones that
apply when the extension is published.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def find_builder(blender: str | None = None) -> list[str]:
    """Command prefix that runs Blender's extension CLI (`... build`, `... validate`)."""
    if blender:
        return [blender, "--factory-startup", "--command", "extension"]
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.submodule_search_locations:
        for location in spec.submodule_search_locations:
            pattern = os.path.join(location, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")
            found = sorted(glob.glob(pattern))
            if found:
                return [sys.executable, found[-1]]
    on_path = shutil.which("blender")
    if on_path:
        return [on_path, "--factory-startup", "--command", "extension"]
    raise SystemExit("build_extension: neither the bpy module nor a `blender` binary was found; "
                     "pass --blender PATH or install bpy")


def build(output_dir: str | os.PathLike, blender: str | None = None) -> list[Path]:
    """Build the zip(s) into output_dir, validate each, and return their paths."""
    out = Path(output_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    builder = find_builder(blender)
    started = time.time() - 1.0
    subprocess.run([*builder, "build", "--source-dir", str(ROOT), "--output-dir", str(out)],
                   check=True, cwd=ROOT)
    built = sorted(p for p in out.glob("neuvol-*.zip") if p.stat().st_mtime >= started)
    if not built:
        raise SystemExit(f"build_extension: Blender's builder wrote no zip into {out}")
    for zip_path in built:
        subprocess.run([*builder, "validate", str(zip_path)], check=True, cwd=ROOT)
    return built


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", required=True, help="directory that receives the zip")
    parser.add_argument("--blender", help="Blender binary to build with (default: the bpy module's builder)")
    args = parser.parse_args(argv)
    try:
        built = build(args.output_dir, args.blender)
    except subprocess.CalledProcessError as err:
        print(f"build_extension: Blender's builder failed ({err.cmd[-2]} exited {err.returncode})",
              file=sys.stderr)
        return 1
    for path in built:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
