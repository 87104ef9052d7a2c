"""`neuvol` end to end on real data, and every user mistake: exit 2, one line, nothing written."""
import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.cli import main
from neuvol.core.evaluation.metrics import psnr
from neuvol.core.volume.files import read_volume
from support.cli import FUEL, run

EPOCHS = 15  # ~35 dB on fuel at 1:5 (6 epochs gave 22.6 dB, too near the 19-20 dB of trivial fields)


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    """One line of the child's stdout within `timeout` seconds: a child that hangs fails the test
    (and is killed by `_killed_on_failure`) instead of hanging the suite with it."""
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: lines.put(proc.stdout.readline()), daemon=True).start()
    try:
        line = lines.get(timeout=timeout)
    except queue.Empty:
        pytest.fail(f"no line from the child in {timeout} s")
    if not line:
        pytest.fail(f"the child closed stdout (exit {proc.poll()})")
    return line


@contextmanager
def _killed_on_failure(proc: subprocess.Popen):
    """Kill and reap the child if the block fails (a timeout included), so none outlives its test."""
    try:
        yield proc
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        raise


@pytest.fixture(scope="module")
def fuel_asset(tmp_path_factory, shared_data):
    """One CLI compression of a small real volume, shared by the tests below."""
    d = tmp_path_factory.mktemp("cli")
    out = d / "fuel.nvol"
    code = main(["compress", str(shared_data / FUEL), "-o", str(out), "--ratio", "5", "--epochs", str(EPOCHS),
                 "--progress", "none", "--json"])
    assert code == 0
    return out


def test_compress_reports_and_meets_the_ratio(fuel_asset, shared_data, capsys):
    code, out, _ = run(capsys, "info", fuel_asset, "--json")
    info = json.loads(out)
    assert code == 0
    assert info["asset_bytes"] == fuel_asset.stat().st_size
    assert info["original_bytes"] == (shared_data / FUEL).stat().st_size == 64 * 33 * 32
    assert info["ratio"] >= 5.0
    assert info["dims"] == [64, 33, 32] and info["epochs"] == EPOCHS
    for key in ("psnr_db", "ratio", "asset_bytes", "original_bytes", "train_seconds", "epochs"):
        assert info[key] is not None


def test_evaluate_agrees_with_what_compress_measured(fuel_asset, shared_data, capsys):
    code, out, _ = run(capsys, "evaluate", fuel_asset, shared_data / FUEL, "--json")
    ev = json.loads(out)
    _, out, _ = run(capsys, "info", fuel_asset, "--json")
    info = json.loads(out)
    assert code == 0
    assert ev["psnr_db"] == pytest.approx(info["psnr_db"], abs=1e-3)
    assert ev["ratio"] == pytest.approx(info["ratio"], rel=1e-6)
    # Learned, not trivial: an all-zero field scores 19.0 dB on fuel, its mean 19.3 dB, fuel
    # mirrored in x 20.2 dB; the asset measured ~35 dB.
    ref = read_volume(shared_data / FUEL).data.astype(np.float64)
    trivial = max(psnr(ref, f) for f in (np.zeros_like(ref), np.full_like(ref, ref.mean()), ref[:, :, ::-1]))
    assert ev["psnr_db"] > trivial + 8, (ev["psnr_db"], trivial)
    # A 13 KB network does not hold a 67 KB volume near-losslessly: above 60 dB the evaluation
    # has compared the asset with its own decode rather than with the volume.
    assert ev["psnr_db"] < 60


@pytest.mark.parametrize("ext", ["raw", "npy", "vdb"])
def test_decode_writes_every_format(fuel_asset, shared_data, tmp_path, capsys, ext):
    """The decoded file is what a user keeps, so it is measured against the original volume: as
    good as the asset (the PSNR compress measured on it), the uint8 formats' rounding included
    (half a step, 59 dB on its own: < 0.1 dB at ~35 dB). A decode misplaced by a voxel, flipped or
    scaled would cost many dB."""
    out = tmp_path / f"fuel_64x33x32_uint8.{ext}"
    code, _, err = run(capsys, "decode", fuel_asset, "-o", out)
    assert code == 0, err
    vol = read_volume(out)
    assert vol.dims == (64, 33, 32)
    assert vol.data.dtype == (np.float32 if ext == "vdb" else np.uint8)
    np.testing.assert_array_equal(vol.index_to_world, read_volume(shared_data / FUEL).index_to_world)
    _, out_json, _ = run(capsys, "info", fuel_asset, "--json")
    asset_psnr = json.loads(out_json)["psnr_db"]
    ref = read_volume(shared_data / FUEL).data
    got = psnr(ref.astype(np.float32), vol.data.astype(np.float32), 255.0)
    assert got == pytest.approx(asset_psnr, abs=0.01 if ext == "vdb" else 0.2)


def test_decode_at_another_resolution_keeps_the_box(fuel_asset, tmp_path, capsys):
    assert run(capsys, "decode", fuel_asset, "-o", tmp_path / "full.vdb")[0] == 0
    assert run(capsys, "decode", fuel_asset, "-o", tmp_path / "half.vdb", "--resolution", 32, 17, 16)[0] == 0
    full, half = read_volume(tmp_path / "full.vdb"), read_volume(tmp_path / "half.vdb")
    assert half.dims == (32, 17, 16)
    corner = lambda v: v.normalised_to_world() @ np.array([0, 0, 0, 1.0])
    far = lambda v: v.normalised_to_world() @ np.array([1, 1, 1, 1.0])
    np.testing.assert_allclose(corner(half), corner(full), atol=1e-5)
    np.testing.assert_allclose(far(half), far(full), atol=1e-5)


def _expect_error(capsys, argv, pattern, out: Path):
    code, stdout, err = run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("neuvol: error: "), err
    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists()
    assert not any(p.name.startswith(".") for p in out.parent.iterdir())  # no temp files left


def _raw(tmp_path, name, data):
    p = tmp_path / name
    data.tofile(p)
    return p


def test_bad_inputs_exit_2_and_write_nothing(tmp_path, capsys, shared_data):
    out = tmp_path / "out.nvol"
    good = np.random.default_rng(0).integers(0, 255, (8, 9, 10), dtype=np.uint8)
    cases = [
        ([tmp_path / "missing_10x9x8_uint8.raw"], "missing_10x9x8_uint8.raw.*no such file|not found|does not exist"),
        ([_raw(tmp_path, "trunc_10x9x8_uint8.raw", good.ravel()[:500])], "trunc_10x9x8_uint8.raw"),
        ([_raw(tmp_path, "dims_10x9x9_uint8.raw", good)], "dims_10x9x9_uint8.raw"),
        ([_raw(tmp_path, "noname.raw", good)], "noname.raw"),
        ([_raw(tmp_path, "odd_10x9x8_complex64.raw", good)], "odd_10x9x8_complex64.raw"),
        ([_raw(tmp_path, "nan_10x9x8_float32.raw", np.where(good > 200, np.nan, good).astype(np.float32))],
         "nan_10x9x8_float32.raw.*NaN"),
        ([_raw(tmp_path, "inf_10x9x8_float32.raw", np.where(good > 200, np.inf, good).astype(np.float32))],
         "inf_10x9x8_float32.raw.*(Inf|inf)"),
        ([_raw(tmp_path, "flat_10x9x8_uint8.raw", np.full((8, 9, 10), 7, np.uint8))], "flat_10x9x8_uint8.raw.*constant"),
        ([shared_data / FUEL, "--ratio", "100000"], "too small"),
        ([shared_data / FUEL, "--ratio", "-3"], "ratio must be positive"),
    ]
    for extra, pattern in cases:
        _expect_error(capsys, ["compress", *extra, "-o", out, "--epochs", "1", "--progress", "none"], pattern, out)


def test_empty_vdb_is_a_user_error(tmp_path, capsys):
    from neuvol.core.volume.files import import_openvdb

    vdb = import_openvdb()
    grid = vdb.FloatGrid()
    grid.name = "density"
    path = tmp_path / "empty.vdb"
    vdb.write(str(path), grids=[grid])
    _expect_error(capsys, ["compress", path, "-o", tmp_path / "e.nvol", "--progress", "none"], "empty.vdb", tmp_path / "e.nvol")


def test_damaged_asset_is_a_user_error(fuel_asset, tmp_path, capsys):
    bad = tmp_path / "bad.nvol"
    blob = bytearray(fuel_asset.read_bytes())
    blob[len(blob) // 2] ^= 1
    bad.write_bytes(bytes(blob))
    for cmd in (["info", bad], ["decode", bad, "-o", tmp_path / "x.raw"]):
        code, _, err = run(capsys, *cmd)
        assert code == 2 and "bad.nvol: not a valid neuvol asset" in err
    assert not (tmp_path / "x.raw").exists()


@pytest.mark.parametrize("how, times", [pytest.param("sigint", 1, marks=pytest.mark.slow),  # 8 s each: the
                                        pytest.param("sigint", 4, marks=pytest.mark.slow),  # default run keeps
                                        ("stdin", 4)],  # what Blender's Cancel sends
                         ids=["ctrl-c", "ctrl-c-repeated", "stop-line-repeated"])
def test_interrupt_keeps_the_best_model_and_reports_done(tmp_path, shared_data, how, times):
    """What the Blender add-on relies on: JSON lines, then a stop request (Ctrl-C, or a `stop`
    line on stdin: what Blender's Cancel sends, on every OS) stops cleanly with a saved asset; an
    impatient second (third, ...) request while it evaluates and saves changes nothing."""
    out = tmp_path / "stopped.nvol"
    proc = subprocess.Popen(
        [sys.executable, "-m", "neuvol.core.cli", "compress", str(shared_data / FUEL), "-o", str(out),
         "--ratio", "5", "--time-limit", "600", "--progress", "jsonl"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with _killed_on_failure(proc):
        first = json.loads(_readline(proc, timeout=600))
        while first["event"] == "phase":  # load, train: then the first epoch's progress
            first = json.loads(_readline(proc, timeout=600))
        assert first["event"] == "progress" and first["epoch"] == 1
        for _ in range(times):
            if how == "sigint":
                proc.send_signal(signal.SIGINT)
            else:
                proc.stdin.write("stop\n")
                proc.stdin.flush()
            time.sleep(0.05)
        rest, err = proc.communicate(timeout=600)
    records = [json.loads(line) for line in rest.splitlines()]
    assert proc.returncode == 0, err
    done = records[-1]
    assert done["event"] == "done" and done["stopped"] == "cancelled"
    assert done["output"] == str(out) and out.stat().st_size == done["asset_bytes"]
    assert done["epochs"] < 50
