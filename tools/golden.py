"""Write one golden set of tests/golden/: assets in one format version, written by the neuvol
release that wrote that version, and the values they decode and render to.

Each set is written once, with that release's code, and committed; tests/test_golden.py pins the
files' SHA-256, so a later change of the format or the evaluator cannot quietly regenerate what it
is tested against. Never rerun a set to "fix" a failing golden test.

    v1: written 2026-12-17 by format-1 neuvol (tiny networks, plain 8-bit grids)
    v2: written 2026-12-18 by 18b5900, format 2 (a rate-trained, entropy-coded grid; a sequence)

    git worktree add /tmp/gold/neuvol <commit of that release>
    PYTHONPATH=/tmp/gold .venv/bin/python tools/golden.py v2
"""
from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

from neuvol.core.asset.format import FORMAT_VERSION, load_asset
from neuvol.core.cli import main
from neuvol.core.evaluation.evaluator import Evaluator
from neuvol.core.render.image_files import load_exr

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
SHARED = ROOT.parent / "shared" / "data"
POINTS = np.random.default_rng(2026).random((256, 3)).astype(np.float32)
RENDER = ["--width", "24", "--height", "16", "--yaw", "40", "--pitch", "25", "--tf", "smoke", "--step", "0.5"]
TINY = ["--epochs", "3", "--channels", "16", "--layers", "2", "--progress", "none"]
# What each set's single volume is compressed with (its sequence: plain grids, as every release).
SINGLE = {"v1": ["--ratio", "12"], "v2": ["--ratio", "12", "--latent-bits", "2"]}


def write_set(name: str) -> None:
    version = int(name[1:])
    if FORMAT_VERSION != version:
        sys.exit(f"error: this neuvol ({sys.modules['neuvol'].__file__}) writes format {FORMAT_VERSION}, not {version}")
    GOLDEN.mkdir(exist_ok=True)
    single, seq = GOLDEN / f"{name}_fuel.nvol", GOLDEN / f"{name}_plume.nvol"
    assert main(["compress", str(SHARED / "volumes/fuel_64x33x32_uint8.raw"), "-o", str(single), *SINGLE[name],
                 *TINY]) == 0
    assert main(["compress", str(SHARED / "sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb"), "--frames", "20-24",
                 "-o", str(seq), "--ratio", "60", "--keyframe-every", "2", *TINY]) == 0
    expected = {}
    for kind, path, times in (("fuel", single, [None]), ("plume", seq, [20.0, 21.5, 24.0])):
        ev = Evaluator(load_asset(path))
        for t in times:
            key = f"{kind}_t{'none' if t is None else f'{t:g}'}"
            expected[f"{key}_points"] = ev.sample(POINTS, t)
            image = GOLDEN / f"{key}.exr"
            assert main(["render", str(path), "-o", str(image), *RENDER] + ([] if t is None else ["--time", str(t)])) == 0
            rgba, depth = load_exr(image)
            image.unlink()
            expected[f"{key}_rgba"], expected[f"{key}_depth"] = rgba, depth
        expected[f"{kind}_sha256"] = np.frombuffer(hashlib.sha256(path.read_bytes()).digest(), np.uint8)
    expected["points"] = POINTS
    np.savez_compressed(GOLDEN / f"{name}_expected.npz", **expected)
    for p in sorted(GOLDEN.glob(f"{name}_*")):
        print(f"{p.name}: {p.stat().st_size} bytes")


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in SINGLE:
        sys.exit(f"usage: tools/golden.py {'|'.join(SINGLE)}")
    write_set(sys.argv[1])
