"""`neuvol` on a few real smoke frames: compress a pattern, decode/render/evaluate at frame times."""
import json
import re

import numpy as np
import pytest

from neuvol.core.cli import main
from neuvol.core.volume.sequence import read_sequence
from neuvol.core.volume.files import read_volume
from support.cli import SMOKE, run


@pytest.fixture(scope="module")
def plume(tmp_path_factory, shared_data):
    """Frames 20-24 in one asset: keyframes 20, 22, 24, trained on 20, 22, 24 only."""
    out = tmp_path_factory.mktemp("seq") / "plume.nvol"
    code = main(["compress", str(shared_data / SMOKE), "--frames", "20-24", "-o", str(out), "--ratio", "40",
                 "--epochs", "3", "--keyframe-every", "2", "--train-every", "2", "--progress", "none", "--json"])
    assert code == 0
    return out


def test_compress_counts_every_source_frame_and_keeps_frame_numbers(plume, shared_data, capsys):
    code, out, _ = run(capsys, "info", plume, "--json")
    info = json.loads(out)
    frames = [read_volume(shared_data / SMOKE.replace("####", f"{n:04d}")) for n in range(20, 25)]
    assert code == 0
    assert info["keyframes"] == [20.0, 22.0, 24.0]
    assert info["sequence"]["frames"] == [20, 21, 22, 23, 24] and info["sequence"]["trained"] == [20, 22, 24]
    assert info["original_bytes"] == sum(f.nbytes for f in frames)
    assert info["ratio"] >= 40
    assert info["network"]["time_encoding"] == "direct"


def test_evaluate_a_pattern_gives_every_frame_and_the_pooled_psnr(plume, shared_data, capsys):
    code, out, _ = run(capsys, "evaluate", plume, shared_data / SMOKE, "--frames", "20-24", "--json")
    ev = json.loads(out)
    _, out, _ = run(capsys, "info", plume, "--json")
    info = json.loads(out)
    assert code == 0
    assert [f["frame"] for f in ev["frames"]] == [20, 21, 22, 23, 24]
    assert [f["trained"] for f in ev["frames"]] == [True, False, True, False, True]
    assert ev["psnr_db"] == pytest.approx(info["psnr_db"], abs=1e-3)  # what compress measured
    mse = np.mean([10 ** (-f["psnr_db"] / 10) for f in ev["frames"]])
    assert ev["psnr_db"] == pytest.approx(-10 * np.log10(mse), abs=1e-2)  # pooled: mean MSE first
    # a subset of frames is placed in the asset's box, with per-frame numbers unchanged
    code, out, _ = run(capsys, "evaluate", plume, shared_data / SMOKE, "--frames", "21-22", "--json")
    sub = json.loads(out)
    assert code == 0 and [f["psnr_db"] for f in sub["frames"]] == pytest.approx(
        [f["psnr_db"] for f in ev["frames"][1:3]], abs=0.02)  # (data range of the subset differs slightly)


def test_decode_at_a_time_and_to_a_frame_pattern(plume, tmp_path, capsys):
    code, _, _ = run(capsys, "decode", plume, "--time", "22", "-o", tmp_path / "t22.npy")
    assert code == 0
    code, out, _ = run(capsys, "decode", plume, "--frames", "21-23", "-o", tmp_path / "f_####.npy", "--json")
    rec = json.loads(out)
    assert code == 0 and rec["times"] == [21.0, 22.0, 23.0]
    assert np.array_equal(np.load(tmp_path / "f_0022.npy"), np.load(tmp_path / "t22.npy"))
    code, _, _ = run(capsys, "decode", plume, "--time", "21.5", "-o", tmp_path / "h.vdb")
    half = read_volume(tmp_path / "h.vdb").data
    assert code == 0 and half.max() > 0
    a, b = np.load(tmp_path / "f_0021.npy"), np.load(tmp_path / "f_0022.npy")
    assert not np.array_equal(a, b)


def test_render_takes_source_frame_times(plume, tmp_path, capsys):
    code, out, _ = run(capsys, "render", plume, "--time", "23.5", "-o", tmp_path / "a.png", "--width", "48",
                       "--height", "48", "--json")
    assert code == 0 and json.loads(out)["coverage"] > 0


@pytest.mark.parametrize("argv, message", [
    (["decode", "{plume}", "-o", "{tmp}/x.npy"], "needs --time T, or an output pattern"),
    (["decode", "{plume}", "--time", "25", "-o", "{tmp}/x.npy"], "--time 25 lies outside the asset's frames 20-24"),
    (["render", "{plume}", "--time", "19.5", "-o", "{tmp}/x.png"], "--time 19.5 lies outside"),
    (["evaluate", "{plume}", "{smoke}", "--frames", "18-21"], r"smoke_0018_64x96x64\.vdb: frame 18 lies outside"),
    (["compress", "{smoke}", "--frames", "20-21,99", "-o", "{tmp}/x.nvol", "--epochs", "1"],
     r"smoke_0099_64x96x64\.vdb: frame 99 is missing"),
    (["compress", "{one}", "--keyframe-every", "5", "-o", "{tmp}/x.nvol"], "--keyframe-every applies to sequences"),
])
def test_sequence_mistakes_are_one_line_errors(plume, shared_data, tmp_path, capsys, argv, message):
    fill = {"plume": str(plume), "tmp": str(tmp_path), "smoke": str(shared_data / SMOKE),
            "one": str(shared_data / SMOKE.replace("####", "0020"))}
    code, _, err = run(capsys, *[a.format(**fill) for a in argv])
    assert code == 2
    assert err.count("\n") == 1 and re.search(message, err), err
    assert not (tmp_path / "x.npy").exists() and not (tmp_path / "x.nvol").exists()


def test_a_directory_of_frames_is_a_sequence(shared_data):
    seq = read_sequence(shared_data / "sequences/smoke_plume/raw")
    assert seq.frames == [9, 19, 29, 39, 49, 59] and seq.dims == (64, 96, 64)
