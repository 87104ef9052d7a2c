"""What the hardware would punish, the emulated device refuses with the kernel, the thread and the
source line: a warp collective reached by part of a warp, shared memory written out of bounds,
a read of shared memory nobody wrote; and a missing barrier shows up under its shuffled order.
Each test runs a deliberately broken copy of the real kernels (cuda/), edited in one place."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from neuvol.core.backends import cuda_emulator
from neuvol.core.backends.cuda_frontend import GpuEvaluator
from neuvol.core.paths import CUDA_DIR
from neuvol.core.errors import EmulatorFault
from support.requirements import require
from test_render_cli import random_asset

HEADER = "fvsrn.cuh"


@pytest.fixture
def asset(tmp_path):
    ok, why = cuda_emulator.emulator_status()
    require(ok, why)
    from neuvol.core.asset.format import load_asset

    return load_asset(random_asset(tmp_path / "a.nvol"))


def broken(tmp_path, old: str, new: str):
    """A copy of cuda/ with `old` replaced by `new` once in cuda/fvsrn.cuh (the edit must apply)."""
    folder = tmp_path / "cuda"
    shutil.copytree(CUDA_DIR, folder)
    text = (folder / HEADER).read_text()
    assert text.count(old) == 1, old
    (folder / HEADER).write_text(text.replace(old, new))
    return cuda_emulator.EmulatedDevice(sources=folder, seed=3)


def sample(asset, device, n=64):
    return GpuEvaluator(asset, device).sample(np.random.default_rng(0).random((n, 3)).astype(np.float32))


def test_the_real_kernels_run_clean(asset):
    values = sample(asset, cuda_emulator.EmulatedDevice(seed=3))
    assert np.all(np.isfinite(values))


def test_a_partial_warp_mma_is_refused(asset, tmp_path):
    device = broken(tmp_path, "  const float bo = bias[L * C];",
                    "  if (lane >= 16) return 0.f;  // half the warp leaves before the output layer's mma\n"
                    "  const float bo = bias[L * C];")
    with pytest.raises(EmulatorFault) as err:
        sample(asset, device)
    message = str(err.value)
    assert "fvsrn_sample" in message and "warp" in message and "fvsrn.cuh:" in message
    assert "reached by 16 of 32 lanes" in message or "diverged" in message


def test_an_out_of_bounds_shared_write_is_refused(asset, tmp_path):
    device = broken(tmp_path, "  __syncthreads();\n  const int warp = threadIdx.x >> 5;",
                    "  smem[SMEM_BYTES + 40000] = 1;  // past the block's shared memory\n"
                    "  __syncthreads();\n  const int warp = threadIdx.x >> 5;")
    with pytest.raises(EmulatorFault, match=r"shared memory access at byte \d+, outside the launch's \d+ bytes "
                                            r"at fvsrn\.cuh:\d+ .*thread \(\d+, 0, 0\)"):
        sample(asset, device)


def test_reading_unwritten_shared_memory_is_refused(asset, tmp_path):
    # The weights' first 16 bytes are not copied: the first layer's first fragment load reads poison.
    device = broken(tmp_path, "for (u64 i = threadIdx.x; i < BLOB_BYTES / 16; i += blockDim.x)",
                    "for (u64 i = threadIdx.x + 1; i < BLOB_BYTES / 16; i += blockDim.x)")
    with pytest.raises(EmulatorFault, match=r"reads shared memory no thread wrote in this launch \(fvsrn\.cuh:\d+\)"):
        sample(asset, device)


def test_a_missing_warp_barrier_shows_up(asset, tmp_path):
    """Without the __syncwarp between writing the staging rows and reading them across lanes,
    a lane reads rows the others have not written yet (poison, NaN) in the shuffled order."""
    device = broken(tmp_path, "  encode(row, u, lat, aff);\n  __syncwarp();", "  encode(row, u, lat, aff);")
    good = sample(asset, cuda_emulator.EmulatedDevice(seed=3))
    bad = sample(asset, device)
    assert not np.array_equal(np.nan_to_num(bad, nan=-1.0), good)
