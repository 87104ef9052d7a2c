"""Bounded memory and time (issue 17): streamed frames, a rotating working set, mapped sources,
a subsampled final evaluation with an honest interval, phases, and training in two processes."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from neuvol.core.cli import main
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError
from neuvol.core.util.memory import parse_size
from neuvol.core.evaluation.quality import sequence_quality
from neuvol.core.volume.sequence import read_sequence, scan_sequence
from neuvol.core.train.settings import TrainSettings
from neuvol.core.train.trainer import FrameTimes, train
from neuvol.core.train.working_set import TrainingFrames, WorkingSet
from support.cli import SMOKE


def test_working_set_visits_every_frame_and_holds_what_it_says():
    """10 frames, 4 resident: each rotation swaps one; within 10 rotations every frame has been
    resident, each slot holds exactly the frame `resident` names, and nothing is loaded twice
    at once (the prefetch reads only the next one)."""
    stack = np.arange(10, dtype=np.uint8)[:, None, None, None] * np.ones((1, 3, 4, 5), np.uint8)
    loads = []
    frames = TrainingFrames(10, (5, 4, 3), lambda j: (loads.append(j), stack[j])[1], (0.0, 9.0), np.dtype(np.uint8))
    ws = WorkingSet(frames, 4, seed=3, device=torch.device("cpu"))
    try:
        assert ws.rotating and ws.data.dtype == torch.uint8  # kept in the source dtype
        seen = set(ws.resident.tolist())
        for _ in range(10):
            assert ws.rotate()
            held = ws.resident.tolist()
            assert len(set(held)) == 4
            assert [int(ws.data[s, 0, 0, 0]) for s in range(4)] == held
            seen |= set(held)
        assert seen == set(range(10))
        assert len(loads) <= 4 + 11  # the first fill, then one per rotation (+ one prefetched)
    finally:
        ws.close()
    whole = WorkingSet(frames, 10, seed=3, device=torch.device("cpu"))
    assert not whole.rotating and whole.resident.tolist() == list(range(10)) and not whole.rotate()


def _moving_blob(frames: int, n: int = 16) -> np.ndarray:
    g = (np.arange(n) + 0.5) / n
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    centres = np.linspace(0.2, 0.8, frames)
    return np.stack([np.exp(-((xx - c) ** 2 + (yy - 0.5) ** 2 + (zz - 0.5) ** 2) / 0.01) for c in centres]
                    ).astype(np.float32)


def test_a_rotating_working_set_learns_every_frame_at_its_own_time():
    """A blob moving across 8 frames (a keyframe each), trained with 3 of them resident at a
    time: decoded at each frame's time, the asset must show that frame's blob, about as well as
    with every frame resident. Measured: RMSE <= 0.021 (all resident: <= 0.018); with the slot
    taken for the frame (the lookup this test guards) 0.044 at every frame, above the 0.035
    between neighbouring frames."""
    from neuvol.core.pipeline.compress import build_asset
    from neuvol.core.evaluation.evaluator import decode_normalised
    from neuvol.core.volume.sequence import VolumeSequence

    stack = _moving_blob(8)
    times = FrameTimes(tuple(float(t) for t in range(8)), tuple(float(t) for t in range(8)))
    cfg = NetworkConfig(channels=16, hidden_layers=2, latent_features=16, latent_res=(8, 8, 8), time_encoding="direct")
    box = VolumeSequence(stack, list(range(8)), np.eye(4), "blob")
    rmse = {}
    for resident in (3, None):
        r = train(TrainingFrames.from_array(stack), cfg,
                  TrainSettings(epochs=48, samples_per_epoch=2**15, batch_size=4096, lr=0.02, threads=1,
                                resident_frames=resident), times=times)
        asset = build_asset(r.model, cfg, box, (0.0, 1.0), {}, list(times.keyframes))
        rmse[resident] = max(np.sqrt(np.mean((decode_normalised(asset, time=float(t)) - stack[t]) ** 2))
                             for t in range(8))
    neighbour = min(np.sqrt(np.mean((stack[t] - stack[t + 1]) ** 2)) for t in range(7))
    assert rmse[3] < 0.75 * neighbour
    assert rmse[3] < 1.5 * rmse[None] + 0.005


def test_streamed_frames_are_the_frames_read_whole(shared_data):
    """The plume's active box grows as it rises: each streamed frame, placed in the union box,
    equals what read_sequence puts there; a process's share of a scan, gathered, is the scan."""
    whole = read_sequence(shared_data / SMOKE, frames=range(18, 30, 3))
    box = scan_sequence(shared_data / SMOKE, frames=range(18, 30, 3))
    assert box.dims == whole.dims and np.allclose(box.index_to_world, whole.index_to_world)
    assert box.frame_bytes == whole.frame_bytes and box.value_range() == whole.value_range()
    for i in range(len(box.frames)):
        assert np.array_equal(box.frame_data(i), whole.data[i])

    class Halves:  # core/train/distributed.Group's share/gather, two ranks in one process
        size = 2

        def __init__(self):
            self.parts = []

        def share(self, items):
            return list(items[self.rank::2])

        def gather(self, mine):
            self.parts.append(mine)
            return self.parts

    group = Halves()
    group.rank = 1  # this rank scans frames 21 and 27 ...
    group.parts = [scan_sequence(shared_data / SMOKE, frames=[18, 24]).records]  # ... rank 0 scanned these
    split = scan_sequence(shared_data / SMOKE, frames=range(18, 30, 3), group=group)
    assert split.frames == box.frames and split.dims == box.dims and split.frame_bytes == box.frame_bytes
    assert [o.tolist() for o in split.offsets] == [o.tolist() for o in box.offsets]


@pytest.fixture(scope="module")
def plume_asset(tmp_path_factory, shared_data):
    out = tmp_path_factory.mktemp("scale") / "plume.nvol"
    assert main(["compress", str(shared_data / SMOKE), "--frames", "24-35", "-o", str(out), "--ratio", "30",
                 "--epochs", "3", "--keyframe-every", "4", "--progress", "none", "--json"]) == 0
    return out


def test_subsampled_evaluation_brackets_the_exact_one(plume_asset, shared_data):
    """The default evaluation's 95 % interval holds the PSNR of every voxel; a frame that is
    wrong (the frames in reverse order) moves it far outside."""
    from neuvol.core.asset.format import load_asset
    from neuvol.core.evaluation.metrics import psnr_from_mse

    asset = load_asset(plume_asset)
    seq = scan_sequence(shared_data / SMOKE, frames=range(24, 36))
    lo, hi = seq.value_range()
    exact = sequence_quality(asset, seq.frames, seq.frame_data, (lo, hi), full=True)
    quick = sequence_quality(asset, seq.frames, seq.frame_data, (lo, hi), full=False, samples=1 << 18)
    assert exact.samples is None and quick.samples is not None
    assert quick.samples == (1 << 18) // 12 < np.prod(asset.dims)
    span = hi - lo
    low, high = quick.psnr_ci95_db(span)
    exact_db = psnr_from_mse(exact.mse * span ** 2, span)
    assert low <= exact_db <= high and high - low < 0.5
    last = len(seq.frames) - 1
    broken = sequence_quality(asset, seq.frames, lambda i: seq.frame_data(last - i), (lo, hi), samples=1 << 18)
    assert psnr_from_mse(broken.mse * span ** 2, span) < low - 1.0


def test_compress_reports_its_phases_memory_and_interval(tmp_path, shared_data):
    """The JSON-lines protocol (what Blender's training job reads) names each phase as it
    begins, and the summary says how much memory was allowed, held and used."""
    out = tmp_path / "p.nvol"
    r = subprocess.run([sys.executable, "-m", "neuvol.core.cli", "compress", str(shared_data / SMOKE),
                        "--frames", "30-37", "-o", str(out), "--ratio", "30", "--epochs", "1", "--progress", "jsonl",
                        "--memory-limit", "20G"], capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in r.stdout.splitlines()]
    phases = [e["phase"] for e in events if e["event"] == "phase"]
    assert phases == ["scan", "load", "train", "evaluate", "save"]
    assert [e["event"] for e in events].index("progress") > 2  # epochs come after scan, load, train
    done = events[-1]
    assert done["event"] == "done" and done["memory"]["limit_bytes"] == 20 << 30
    assert done["memory"]["resident_frames"] == 8 and done["memory"]["peak_resident_bytes"] > 0
    # 8 frames of 61x93x61 (346k voxels) are under the 2^22 / 8 samples a frame: measured exactly.
    assert done["evaluation"] == {"method": "every voxel"}


def test_memory_limit_mistakes_are_one_line(tmp_path, shared_data, capsys):
    assert parse_size("1.5G") == 3 << 29 and parse_size("512M") == 512 << 20 and parse_size("4096") == 4096
    with pytest.raises(NeuvolError, match="not a size"):
        parse_size("lots")
    out = tmp_path / "p.nvol"
    for limit, message in (("64M", "--memory-limit 64 MiB is too small"), ("eight", "not a size like 8G")):
        code = main(["compress", str(shared_data / SMOKE), "--frames", "30-33", "-o", str(out), "--epochs", "1",
                     "--progress", "none", "--memory-limit", limit])
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def _write_big_uint8(path: Path, n: int) -> None:
    """A smooth n^3 uint8 field (a shell and a gradient), written a slab at a time."""
    data = np.lib.format.open_memmap(path.with_suffix(".npy"), mode="w+", dtype=np.uint8, shape=(n, n, n))
    g = (np.arange(n, dtype=np.float32) + 0.5) / n
    yy, xx = np.meshgrid(g, g, indexing="ij")
    for z in range(n):
        r = np.sqrt((xx - 0.5) ** 2 + (yy - 0.5) ** 2 + (g[z] - 0.5) ** 2)
        data[z] = np.clip(255 * (np.exp(-((r - 0.3) / 0.05) ** 2) + 0.3 * xx), 0, 255).astype(np.uint8)
    data.flush()
    del data
    raw = np.load(path.with_suffix(".npy"), mmap_mode="r")
    raw.tofile(path)
    del raw
    path.with_suffix(".npy").unlink()


@pytest.mark.slow  # half a minute (384^3) to minutes (640^3): a scan written, then trained once
@pytest.mark.parametrize("n", [pytest.param(384, id="384^3"), pytest.param(640, id="640^3")])
def test_a_large_uint8_scan_trains_in_about_its_own_size(tmp_path, n):
    """Peak memory = what PyTorch and numba take + the source (mapped, in uint8) + a bounded
    rest. Before: a float32 normalised copy, a float32 decode and their temporaries came on top
    (~10x the source)."""
    src = tmp_path / f"big_{n}x{n}x{n}_uint8.raw"
    _write_big_uint8(src, n)
    base = subprocess.run([sys.executable, "-c", "import resource, torch, numba, neuvol.core.evaluation.evaluator, "
                           "neuvol.core.train.trainer; print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"],
                          capture_output=True, text=True, check=True, timeout=300)
    baseline = int(base.stdout) * 1024
    r = subprocess.run([sys.executable, "-m", "neuvol.core.cli", "compress", str(src), "-o", str(tmp_path / "b.nvol"),
                        "--ratio", "200", "--epochs", "1", "--progress", "none", "--json"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    peak = json.loads(r.stdout)["memory"]["peak_resident_bytes"]
    source = n ** 3
    assert peak < baseline + source + (320 << 20), (peak >> 20, baseline >> 20, source >> 20)


@pytest.mark.skipif(shutil.which("torchrun", path=os.path.dirname(sys.executable)) is None,
                    reason="torchrun not beside this Python")
@pytest.mark.slow  # a minute: three trainings, two of them in two processes
def test_two_processes_train_one_asset_as_well_as_one(tmp_path, shared_data):
    """torchrun with 2 CPU processes (gloo), each on half of the frames, against one process
    with the same steps and total samples: the same quality within the spread two seeds of the
    lone process give (plus 0.5 dB), and the asset loads and renders like any other."""
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    common = ["compress", str(shared_data / SMOKE), "--frames", "28-39", "--ratio", "60", "--epochs", "4",
              "--keyframe-every", "4", "--progress", "none", "--json"]

    def run(prefix, out, seed):
        r = subprocess.run(prefix + common + ["-o", str(out), "--seed", str(seed)], capture_output=True, text=True,
                           timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert r.returncode == 0, r.stderr[-2000:]
        return json.loads(r.stdout[r.stdout.index("{"):])

    lone = [run([sys.executable, "-m", "neuvol.core.cli"], tmp_path / f"one{s}.nvol", s) for s in (0, 1)]
    both = run([torchrun, "--standalone", "--nproc-per-node", "2", "-m", "neuvol.core.cli"],
               tmp_path / "two.nvol", 0)
    spread = abs(lone[0]["psnr_db"] - lone[1]["psnr_db"])
    assert abs(both["psnr_db"] - lone[0]["psnr_db"]) <= spread + 0.5, (both["psnr_db"], lone)
    assert both["epochs"] == lone[0]["epochs"] == 4
    from neuvol.core.asset.format import load_asset

    asset = load_asset(tmp_path / "two.nvol")
    assert asset.header["training"]["processes"] == 2
    png = tmp_path / "two.png"
    assert main(["render", str(tmp_path / "two.nvol"), "--time", "33", "-o", str(png), "--width", "32",
                 "--height", "32"]) == 0 and png.stat().st_size > 0
