"""Version-1 assets written on 2026-12-17 (tools/golden_v1.py) keep loading, decoding and
rendering as they did then. The asset round-trip tests only read what the same code just wrote,
so a layout change would pass them; these files are fixed bytes (their SHA-256 is pinned) and
their decoded values and images were recorded when they were made."""
import hashlib
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.asset import PREFIX, load_asset
from neuvol.core.cli import main
from neuvol.core.evaluator import Evaluator
from neuvol.core.image_io import load_exr

GOLDEN = Path(__file__).parent / "golden"
RENDER = ["--width", "24", "--height", "16", "--yaw", "40", "--pitch", "25", "--tf", "smoke", "--step", "0.5"]
CASES = [("fuel", None), ("plume", 20.0), ("plume", 21.5), ("plume", 24.0)]


@pytest.fixture(scope="module")
def expected():
    with np.load(GOLDEN / "v1_expected.npz", allow_pickle=False) as f:
        return dict(f)


@pytest.mark.parametrize("name", ["fuel", "plume"])
def test_the_golden_files_are_the_v1_bytes_they_were(name, expected):
    data = (GOLDEN / f"v1_{name}.nvol").read_bytes()
    assert hashlib.sha256(data).digest() == expected[f"{name}_sha256"].tobytes()
    assert PREFIX.unpack_from(data)[1] == 1  # format version 1


@pytest.mark.parametrize("name, time", CASES, ids=[f"{n}-{t}" for n, t in CASES])
def test_v1_assets_decode_and_render_as_recorded(name, time, expected, tmp_path):
    """Values to 1e-5 (numba may contract multiply-adds differently on another CPU), images to
    1e-4 after a ray's accumulation."""
    key = f"{name}_t{'none' if time is None else f'{time:g}'}"
    asset = load_asset(GOLDEN / f"v1_{name}.nvol")
    got = Evaluator(asset).sample(expected["points"], time)
    np.testing.assert_allclose(got, expected[f"{key}_points"], atol=1e-5, rtol=0)
    image = tmp_path / "r.exr"
    assert main(["render", str(GOLDEN / f"v1_{name}.nvol"), "-o", str(image), *RENDER]
                + ([] if time is None else ["--time", str(time)])) == 0
    rgba, depth = load_exr(image)
    np.testing.assert_allclose(rgba, expected[f"{key}_rgba"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(depth, expected[f"{key}_depth"], atol=1e-4, rtol=1e-5)
    assert rgba[..., 3].max() > 0.05  # the recorded image shows the volume, not an empty frame
