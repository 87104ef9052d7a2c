"""Assets of every format version so far keep loading, decoding and rendering as they did when
they were written (tools/golden.py): v1 on 2026-12-17 by format-1 neuvol, v2 on 2026-12-18 by
18b5900 (a rate-trained, entropy-coded grid). The asset round-trip
tests only read what the same code just wrote, so a layout change would pass them; these files
are fixed bytes (their SHA-256 is pinned) and their decoded values and images were recorded by
the release that wrote them."""
import hashlib
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.asset.format import PREFIX, load_asset
from neuvol.core.cli import main
from neuvol.core.evaluation.evaluator import Evaluator
from neuvol.core.render.image_files import load_exr

GOLDEN = Path(__file__).parent / "golden"
RENDER = ["--width", "24", "--height", "16", "--yaw", "40", "--pitch", "25", "--tf", "smoke", "--step", "0.5"]
SETS = ["v1", "v2"]
CASES = [("fuel", None), ("plume", 20.0), ("plume", 21.5), ("plume", 24.0)]


@pytest.fixture(scope="module", params=SETS)
def golden(request):
    with np.load(GOLDEN / f"{request.param}_expected.npz", allow_pickle=False) as f:
        return request.param, dict(f)


@pytest.mark.parametrize("name", ["fuel", "plume"])
def test_the_golden_files_are_the_bytes_they_were(name, golden):
    version, expected = golden
    data = (GOLDEN / f"{version}_{name}.nvol").read_bytes()
    assert hashlib.sha256(data).digest() == expected[f"{name}_sha256"].tobytes()
    assert PREFIX.unpack_from(data)[1] == int(version[1:])  # the format version of the set


def test_the_v2_set_holds_an_entropy_coded_grid():
    asset = load_asset(GOLDEN / "v2_fuel.nvol")
    assert asset.format_version == 2 and asset.header["latent_coding"]["method"] == "rate"


@pytest.mark.parametrize("name, time", CASES, ids=[f"{n}-{t}" for n, t in CASES])
def test_assets_decode_and_render_as_recorded(name, time, golden, tmp_path):
    """Values to 1e-5 (numba may contract multiply-adds differently on another CPU), images to
    1e-4 after a ray's accumulation."""
    version, expected = golden
    key = f"{name}_t{'none' if time is None else f'{time:g}'}"
    path = GOLDEN / f"{version}_{name}.nvol"
    got = Evaluator(load_asset(path)).sample(expected["points"], time)
    np.testing.assert_allclose(got, expected[f"{key}_points"], atol=1e-5, rtol=0)
    image = tmp_path / "r.exr"
    assert main(["render", str(path), "-o", str(image), *RENDER] + ([] if time is None else ["--time", str(time)])) == 0
    rgba, depth = load_exr(image)
    np.testing.assert_allclose(rgba, expected[f"{key}_rgba"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(depth, expected[f"{key}_depth"], atol=1e-4, rtol=1e-5)
    assert rgba[..., 3].max() > 0.05  # the recorded image shows the volume, not an empty frame
