"""Write the golden version-1 assets of tests/golden/ and the values they decode and render to.

Run once, when the files were made (2026-12-17, format version 1); the files are committed and
tests/test_golden_v1.py pins their SHA-256, so a later change of the format or the evaluator
cannot quietly regenerate what it is tested against. Rerun only to add a new golden set, never to
"fix" a failing golden test.

    .venv/bin/python tools/golden_v1.py
"""
from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent))

from neuvol.core.asset import load_asset  # noqa: E402
from neuvol.core.cli import main  # noqa: E402
from neuvol.core.evaluator import Evaluator  # noqa: E402

GOLDEN = ROOT / "tests" / "golden"
SHARED = ROOT.parent / "shared" / "data"
POINTS = np.random.default_rng(2026).random((256, 3)).astype(np.float32)
RENDER = ["--width", "24", "--height", "16", "--yaw", "40", "--pitch", "25", "--tf", "smoke", "--step", "0.5"]


def main_() -> None:
    GOLDEN.mkdir(exist_ok=True)
    single, seq = GOLDEN / "v1_fuel.nvol", GOLDEN / "v1_plume.nvol"
    assert main(["compress", str(SHARED / "volumes/fuel_64x33x32_uint8.raw"), "-o", str(single), "--ratio", "12",
                 "--epochs", "3", "--channels", "16", "--layers", "2", "--progress", "none"]) == 0
    assert main(["compress", str(SHARED / "sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb"), "--frames", "20-24",
                 "-o", str(seq), "--ratio", "60", "--epochs", "3", "--channels", "16", "--layers", "2",
                 "--keyframe-every", "2", "--progress", "none"]) == 0
    expected = {}
    for name, path, times in (("fuel", single, [None]), ("plume", seq, [20.0, 21.5, 24.0])):
        asset = load_asset(path)
        ev = Evaluator(asset)
        for t in times:
            key = f"{name}_t{'none' if t is None else f'{t:g}'}"
            expected[f"{key}_points"] = ev.sample(POINTS, t)
            image = GOLDEN / f"{key}.exr"
            assert main(["render", str(path), "-o", str(image), *RENDER] + ([] if t is None else ["--time", str(t)])) == 0
            from neuvol.core.image_io import load_exr

            rgba, depth = load_exr(image)
            image.unlink()
            expected[f"{key}_rgba"], expected[f"{key}_depth"] = rgba, depth
        expected[f"{name}_sha256"] = np.frombuffer(hashlib.sha256(path.read_bytes()).digest(), np.uint8)
    expected["points"] = POINTS
    np.savez_compressed(GOLDEN / "v1_expected.npz", **expected)
    for p in sorted(GOLDEN.iterdir()):
        print(f"{p.name}: {p.stat().st_size} bytes")


if __name__ == "__main__":
    main_()
