"""Build the neuvol Blender extension zips with Blender's own builder, then validate them.

    python tools/build_extension.py --output-dir DIR [--platform linux-x64 ...] [--blender PATH]
    python tools/build_extension.py --output-dir DIR --no-wheels      # development zip

Blender's Python has numpy but not numba, which the CPU evaluator (core/cpu_kernels/forward.py) compiles
with, nor OpenEXR (core/render/image_files.py), nor constriction (the entropy coder of asset format 2,
core/asset/section_coding.py), so a release zip bundles the pinned numba, llvmlite, openexr and
constriction wheels (BUNDLED) for its platform:
one zip per platform (`--split-platforms`), each carrying only its own wheels. The wheels are
downloaded once with `pip download` into the ignored cache `.whl/` at the repo root. The committed
blender_manifest.toml names no wheels (their file names carry platform tags that only pip knows),
so the build copies the source into a staging folder and writes the manifest there with the
`wheels` list. `--no-wheels` builds the single platform-free zip straight from the tree, for a
Blender whose Python already has numba (the PyPI bpy module in our venv).

Blender's builder is either `blender --command extension build` or the script
`scripts/addons_core/bl_pkg/cli/blender_ext.py` that the PyPI `bpy` wheel ships (the same code,
run by any Python). Using it rather than our own zip code means the manifest's `[build]`
exclusions and Blender's validation are the ones that apply when the extension is published.
"""
from __future__ import annotations

import argparse
import fnmatch
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WHEEL_CACHE = ROOT / ".whl"
PYTHON_VERSION = "3.11"  # Blender 4.2 LTS to 5.0
BUNDLED = ("numba==0.68.1", "llvmlite==0.50.0", "openexr==3.5.3", "constriction==0.5.0")

# Blender platform -> (pip --platform tags, (prefix, suffix) a wheel's platform tag must have).
# numba 0.68 has no macOS x64 wheel, and its arm64 wheel needs macOS 12. pip takes an explicit
# manylinux tag literally (macOS tags it widens to older releases itself), so every glibc
# baseline a bundled wheel is built for is named: constriction's is manylinux_2_17.
PLATFORMS = {
    "linux-x64": (("manylinux_2_28_x86_64", "manylinux_2_17_x86_64"), ("manylinux", "_x86_64")),
    "windows-x64": (("win_amd64",), ("win_amd64", "")),
    "macos-arm64": (("macosx_12_0_arm64",), ("macosx_", "_arm64")),
}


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


def _wheel_fits(filename: str, requirement: str, platform: str) -> bool:
    name, version = requirement.split("==")
    parts = filename[:-len(".whl")].split("-")
    if len(parts) not in (5, 6) or parts[0].lower() != name.replace("-", "_") or parts[1] != version:
        return False
    cp = "cp" + PYTHON_VERSION.replace(".", "")
    prefix, suffix = PLATFORMS[platform][1]
    return parts[-3] == cp and any(t.startswith(prefix) and t.endswith(suffix) for t in parts[-1].split("."))


def fetch_wheels(platform: str, cache: Path = WHEEL_CACHE) -> list[Path]:
    """The BUNDLED wheels for one Blender platform, downloading only those not in the cache."""
    cache.mkdir(parents=True, exist_ok=True)
    found = []
    for requirement in BUNDLED:
        def cached():
            return sorted(p for p in cache.glob("*.whl") if _wheel_fits(p.name, requirement, platform))

        if not cached():
            subprocess.run([sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "--quiet",
                            "--only-binary=:all:", "--no-deps", "--implementation", "cp",
                            "--python-version", PYTHON_VERSION,
                            *(a for tag in PLATFORMS[platform][0] for a in ("--platform", tag)),
                            "--dest", str(cache), requirement], check=True)
        wheels = cached()
        if not wheels:
            raise SystemExit(f"build_extension: pip found no {requirement} wheel for {platform}")
        found.append(wheels[-1])
    return found


def _excluded(rel: str, is_dir: bool, patterns: list[str]) -> bool:
    """The manifest's gitignore-style `paths_exclude_pattern` (the builder applies it again)."""
    for pattern in patterns:
        if pattern.endswith("/") and not is_dir:
            continue
        body = pattern.strip("/")
        if fnmatch.fnmatch(rel if pattern.startswith("/") else rel.rpartition("/")[2], body):
            return True
    return False


def stage_source(stage: Path, platforms: list[str], wheels: list[Path]) -> None:
    """Copy the shipped part of the tree into `stage`, add wheels/ and a manifest naming them."""
    text = (ROOT / "blender_manifest.toml").read_text()
    patterns = tomllib.loads(text).get("build", {}).get("paths_exclude_pattern", [])

    def ignore(directory, names):
        rel_dir = Path(directory).relative_to(ROOT).as_posix()
        prefix = "" if rel_dir == "." else rel_dir + "/"
        return {n for n in names if _excluded(prefix + n, os.path.isdir(os.path.join(directory, n)), patterns)}

    shutil.copytree(ROOT, stage, ignore=ignore)
    (stage / "wheels").mkdir()
    for wheel in wheels:
        shutil.copy2(wheel, stage / "wheels" / wheel.name)
    listed = "".join(f'  "./wheels/{w.name}",\n' for w in wheels)
    quoted = ", ".join(f'"{p}"' for p in platforms)
    text, count = re.subn(r"^platforms\s*=\s*\[[^\]]*\]", f"platforms = [{quoted}]\nwheels = [\n{listed}]",
                          text, count=1, flags=re.MULTILINE)
    if count != 1:
        raise SystemExit("build_extension: blender_manifest.toml has no top-level `platforms = [...]`")
    (stage / "blender_manifest.toml").write_text(text)


def build(output_dir: str | os.PathLike, blender: str | None = None, wheels: bool = True,
          platforms: list[str] | None = None, cache: Path = WHEEL_CACHE) -> list[Path]:
    """Build the zip(s) into output_dir, validate each, and return their paths.

    wheels: one zip per platform with that platform's BUNDLED wheels; else one zip
    without them, built straight from the tree.
    """
    out = Path(output_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    builder = find_builder(blender)
    started = time.time() - 1.0
    if wheels:
        platforms = list(platforms or PLATFORMS)
        unknown = sorted(set(platforms) - set(PLATFORMS))
        if unknown:
            raise SystemExit(f"build_extension: no wheels known for {', '.join(unknown)} "
                             f"(known: {', '.join(PLATFORMS)})")
        files = [w for p in platforms for w in fetch_wheels(p, cache)]
        with tempfile.TemporaryDirectory(prefix="neuvol-stage-") as tmp:
            stage = Path(tmp) / "neuvol"
            stage_source(stage, platforms, files)
            subprocess.run([*builder, "build", "--source-dir", str(stage), "--output-dir", str(out),
                            "--split-platforms"], check=True, cwd=stage)
    else:
        subprocess.run([*builder, "build", "--source-dir", str(ROOT), "--output-dir", str(out)],
                       check=True, cwd=ROOT)
    built = sorted(p for p in out.glob("neuvol-*.zip") if p.stat().st_mtime >= started)
    if not built:
        raise SystemExit(f"build_extension: Blender's builder wrote no zip into {out}")
    for zip_path in built:
        subprocess.run([*builder, "validate", str(zip_path)], check=True, cwd=out)
    return built


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", required=True, help="directory that receives the zip(s)")
    parser.add_argument("--blender", help="Blender binary to build with (default: the bpy module's builder)")
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORMS), dest="platforms",
                        help="build for this platform only (repeatable; default: all)")
    parser.add_argument("--no-wheels", action="store_true",
                        help="one zip without the bundled wheels, for a Blender whose Python has them")
    parser.add_argument("--wheel-cache", type=Path, default=WHEEL_CACHE, help="where downloaded wheels are kept")
    args = parser.parse_args(argv)
    try:
        built = build(args.output_dir, args.blender, wheels=not args.no_wheels, platforms=args.platforms,
                      cache=args.wheel_cache)
    except subprocess.CalledProcessError as err:
        print(f"build_extension: {' '.join(map(str, err.cmd[:4]))} ... exited {err.returncode}", file=sys.stderr)
        return 1
    for path in built:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
