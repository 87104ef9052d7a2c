"""The size target is met by the whole file, for any shape and ratio the budget accepts."""
import numpy as np
import pytest

from neuvol.core.pipeline.budget import BRICK_SHARE, HEADER_RESERVE, choose_brick, fit_latent_res
from neuvol.core.asset.bricks import brick_grid_bytes
from neuvol.core.pipeline.compress import build_asset
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError
from neuvol.core.model.torch_fvsrn import FVSRN
from neuvol.core.volume.volume import Volume

DIMS = [(256, 256, 128), (64, 96, 64), (302, 302, 302), (193, 229, 193), (66, 66, 66)]
RATIOS = [10, 30, 100, 300]
DEFAULT, SMALL = NetworkConfig(), NetworkConfig(channels=16, hidden_layers=1)
# The default network's fp16 weights alone (7.4 KB) exceed 1:100 of a uint8 64x96x64 (3.9 KB) or
# 66^3 (2.9 KB); the small one (1.1 KB of weights) fits 1:100 of both, and 1:300 of neither, whose
# budgets (1.3 KB, 958 B) barely hold the 1 KiB header reserve.
TOO_SMALL = [((64, 96, 64), 100, "default"), ((64, 96, 64), 300, "default"), ((66, 66, 66), 100, "default"),
             ((66, 66, 66), 300, "default"), ((64, 96, 64), 300, "small"), ((66, 66, 66), 300, "small")]
CASES = [(d, r, "default") for d in DIMS for r in RATIOS if (d, r, "default") not in TOO_SMALL] \
    + [((64, 96, 64), 100, "small"), ((66, 66, 66), 100, "small")]


@pytest.mark.parametrize("dims, ratio, net", CASES)
def test_grid_fills_but_never_exceeds_the_budget(dims, ratio, net):
    """Every case outside TOO_SMALL must fit (a refusal fails the test; it used to pass it)."""
    base = {"default": DEFAULT, "small": SMALL}[net]
    src = int(np.prod(dims))
    limit = src // ratio
    brick = choose_brick(dims, limit)
    cfg = fit_latent_res(base, dims, limit, brick)
    rx, ry, rz = cfg.latent_res
    grid = 16 * rx * ry * rz
    fixed = 2 * cfg.parameter_count() + 16 * 8 + brick_grid_bytes(dims, brick)
    assert fixed + grid + 1024 <= limit
    # filled: one more texel step on any axis would not fit
    assert fixed + 16 * (rx + 1) * (ry + 1) * (rz + 1) + 1024 > limit
    assert brick_grid_bytes(dims, brick) <= BRICK_SHARE * limit or brick == 64
    # the grid keeps the volume's aspect within a texel
    scale = np.array(cfg.latent_res) / np.array(dims)
    assert scale.max() - scale.min() <= 1.0 / min(cfg.latent_res) + 1e-9 or min(cfg.latent_res) == 2


@pytest.mark.parametrize("dims, ratio, net", TOO_SMALL)
def test_a_budget_below_the_smallest_asset_is_refused(dims, ratio, net):
    """The cases no grid can meet: refused with the smallest size that would fit (what the user
    needs to pick a ratio), and only these: each really is below that size."""
    base = {"default": DEFAULT, "small": SMALL}[net]
    limit = int(np.prod(dims)) // ratio
    brick = choose_brick(dims, limit)
    # the file with a 2x2x2 grid: header reserve, fp16 weights, grid ranges, brick grid, 8 texels
    need = HEADER_RESERVE + 2 * base.parameter_count() + 16 * 8 + brick_grid_bytes(dims, brick) + 16 * 8
    assert limit < need
    with pytest.raises(NeuvolError, match=rf"^budget of {limit} bytes is too small: the smallest asset for this "
                                          rf"network is {need} bytes; lower --ratio or use a smaller network$"):
        fit_latent_res(base, dims, limit, brick)


def test_real_asset_file_fits(tmp_path):
    dims = (64, 96, 64)
    limit = int(np.prod(dims) * 4 / 50)  # float32 source at 1:50
    brick = choose_brick(dims, limit)
    cfg = fit_latent_res(NetworkConfig(), dims, limit, brick)
    vol = Volume(np.zeros(dims[::-1], np.float32), source="/some/long/path/smoke_0001_64x96x64.vdb")
    asset = build_asset(FVSRN(cfg), cfg, vol, (0.0, 3.0), {"source": {"name": "smoke_0001_64x96x64.vdb", "sha256": "f" * 64},
                                                            "training": {"epochs": 123456, "seconds": 299.99},
                                                            "quality": {"psnr_db": 41.123, "max_abs_error": 0.1234567, "ratio": 200.1}})
    from neuvol.core.asset.bricks import compute_brick_grid
    asset.bricks = compute_brick_grid(np.zeros(dims[::-1], np.float32), brick)
    assert len(asset.to_bytes()) <= limit


def test_impossible_budget_says_what_would_fit():
    with pytest.raises(NeuvolError, match=r"fuel.raw: budget of 1000 bytes is too small: the smallest asset .* is \d+ bytes"):
        fit_latent_res(NetworkConfig(), (64, 33, 32), 1000, 8, source="fuel.raw")
