"""Farm rendering: `neuvol render/decode --frames A-B -o out_####.ext`, one file per source frame,
each written on its own and atomically, resumable (frames already whole are skipped)."""
import json
import re
import select
import signal
import subprocess
import sys

import numpy as np
import pytest

from neuvol.core.cli import main
from neuvol.core.evaluation.to_files import box_index_to_world, decoded_file_problem
from neuvol.core.render.image_files import image_problem, load_exr, load_png, save_exr, save_png
from neuvol.core.volume.files import read_volume
from test_render_cli import random_asset
from support.cli import SMOKE, run

SIZE = ["--width", "32", "--height", "32", "--tf", "smoke"]


@pytest.fixture(scope="module")
def plume(tmp_path_factory, shared_data):
    """Frames 20-23 of the real plume in one tiny asset (keyframes 20 and 23), trained briefly."""
    out = tmp_path_factory.mktemp("farm") / "plume.nvol"
    assert main(["compress", str(shared_data / SMOKE), "--frames", "20-23", "-o", str(out), "--ratio", "40",
                 "--epochs", "2", "--keyframe-every", "3", "--progress", "none", "--json"]) == 0
    return out


def stamps(paths):
    """(inode, mtime) per file: a frame written again is a new file (atomic replace), so both change."""
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in paths}


def statuses(record):
    return {f["frame"]: f["status"] for f in record["frames"]}


def test_render_frames_writes_each_frame_as_render_at_that_time(plume, tmp_path, capsys):
    code, out, _ = run(capsys, "render", plume, "--frames", "20-23", "-o", tmp_path / "f_####.exr", *SIZE, "--json")
    rec = json.loads(out)
    assert code == 0 and statuses(rec) == {n: "rendered" for n in range(20, 24)}
    assert rec["rendered"] == 4 and rec["skipped"] == 0 and (rec["width"], rec["height"]) == (32, 32)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"f_{n:04d}.exr" for n in range(20, 24)]  # no temp files
    frames = {n: load_exr(tmp_path / f"f_{n:04d}.exr") for n in range(20, 24)}
    for n in (20, 21.0, 23):  # a keyframe, a frame between keyframes, the last keyframe
        code, _, _ = run(capsys, "render", plume, "--time", n, "-o", tmp_path / "t.exr", *SIZE)
        rgba, depth = load_exr(tmp_path / "t.exr")
        assert code == 0 and rgba.shape == (32, 32, 4) and rgba[..., 3].max() > 0
        assert np.array_equal(frames[int(n)][0], rgba) and np.array_equal(frames[int(n)][1], depth)  # bit for bit
    assert not np.array_equal(frames[20][0], frames[23][0])  # the time did change between frames
    # a step and a list, to PNG
    code, out, _ = run(capsys, "render", plume, "--frames", "20-23:2", "-o", tmp_path / "p_%04d.png", *SIZE)
    assert code == 0 and sorted(p.name for p in tmp_path.glob("p_*")) == ["p_0020.png", "p_0022.png"]
    assert load_png(tmp_path / "p_0022.png").shape == (32, 32, 4)
    code, out, _ = run(capsys, "render", plume, "--frames", "21,23", "-o", tmp_path / "p_%04d.png", *SIZE)
    assert code == 0 and out.splitlines()[-1].startswith(f"{tmp_path / 'p_%04d.png'}: 2 frames (21,23): 2 rendered")


def test_render_frames_resumes_only_missing_and_broken_frames(plume, tmp_path, capsys):
    pattern = tmp_path / "f_####.exr"
    files = [tmp_path / f"f_{n:04d}.exr" for n in range(20, 24)]
    assert run(capsys, "render", plume, "--frames", "20-23", "-o", pattern, *SIZE)[0] == 0
    files[1].unlink()  # a frame never written
    with open(files[2], "r+b") as f:  # a frame cut short (a writer killed without atomic writes)
        f.truncate(files[2].stat().st_size // 2)
    kept = stamps([files[0], files[3]])
    code, out, _ = run(capsys, "render", plume, "--frames", "20-23", "-o", pattern, *SIZE)
    lines = out.splitlines()
    assert code == 0 and len(lines) == 5
    assert lines[0] == f"{files[0]}: skipped (already done)" and lines[3] == f"{files[3]}: skipped (already done)"
    assert re.fullmatch(rf"{re.escape(str(files[1]))}: rendered in \d+\.\d\d s", lines[1])
    assert re.fullmatch(rf"{re.escape(str(files[2]))}: rendered in .* s \(replaced: truncated EXR .*\)", lines[2])
    assert lines[4] == f"{pattern}: 4 frames (20-23): 2 rendered, 2 skipped (already done), 32x32"
    assert stamps([files[0], files[3]]) == kept
    assert all(image_problem(p, 32, 32) is None for p in files)
    # all done: nothing to render; another size is not done; --overwrite renders everything
    code, out, _ = run(capsys, "render", plume, "--frames", "20-23", "-o", pattern, *SIZE, "--json")
    assert code == 0 and set(statuses(json.loads(out)).values()) == {"skipped"}
    before = stamps(files)
    code, out, _ = run(capsys, "render", plume, "--frames", "22-23", "-o", pattern, *SIZE, "--width", "40", "--json")
    rec = json.loads(out)
    assert code == 0 and statuses(rec) == {22: "rendered", 23: "rendered"}
    assert rec["frames"][0]["replaced"] == "32x32, not 40x32" and load_exr(files[3])[0].shape == (32, 40, 4)
    assert stamps(files[:2]) == {k: before[k] for k in (files[0].name, files[1].name)}
    before = stamps(files)
    code, out, _ = run(capsys, "render", plume, "--frames", "20-23", "-o", pattern, *SIZE, "--json", "--overwrite")
    rec = json.loads(out)
    assert code == 0 and rec["rendered"] == 4 and {f["replaced"] for f in rec["frames"]} == {"overwritten"}
    after = stamps(files)
    assert all(after[p.name] != before[p.name] for p in files)


def test_a_pattern_alone_renders_every_source_frame(plume, tmp_path, capsys):
    code, out, _ = run(capsys, "render", plume, "-o", tmp_path / "all_####.png", *SIZE, "--json")
    assert code == 0 and sorted(statuses(json.loads(out))) == [20, 21, 22, 23]


def test_a_killed_render_leaves_only_whole_frames_and_the_rerun_finishes(plume, tmp_path):
    """SIGKILL a range render while it writes frames: whatever bears a frame's name is a whole
    image (atomic writes), and the rerun renders exactly the frames that are not there."""
    pattern = tmp_path / "k_####.exr"
    argv = [sys.executable, "-m", "neuvol.core.cli", "render", str(plume), "--frames", "20-23", "-o", str(pattern),
            "--width", "160", "--height", "160", "--tf", "smoke", "--threads", "1"]
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        ready, _, _ = select.select([child.stdout], [], [], 120)  # never wait forever on a stuck child
        assert ready and "rendered" in child.stdout.readline()  # the first frame is on disk; kill in the next
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
        child.stdout.close()
    done = {p.name for p in tmp_path.glob("k_*.exr")}
    assert all(image_problem(tmp_path / name, 160, 160) is None for name in done) and "k_0020.exr" in done
    for leftover in tmp_path.glob(".k_*.tmp"):  # an interrupted atomic write's own temporary file
        leftover.unlink()
    code = main(["render", str(plume), "--frames", "20-23", "-o", str(pattern), "--width", "160", "--height", "160",
                 "--tf", "smoke", "--json"])
    assert code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"k_{n:04d}.exr" for n in range(20, 24)]


R, D = ["render", "{plume}"], ["decode", "{plume}"]


@pytest.mark.parametrize("argv, message", [
    (R + ["--frames", "20-23", "-o", "{tmp}/x.exr"], r"x\.exr: --frames needs an output pattern like x_####\.exr"),
    (["render", "{one}", "--frames", "0-3", "-o", "{tmp}/x_####.exr"],
     r"one\.nvol: --frames needs a sequence asset; this asset holds a single volume"),
    (["render", "{one}", "-o", "{tmp}/x_####.exr"], r"one\.nvol: a frame pattern needs a sequence asset"),
    (R + ["--frames", "18-21", "-o", "{tmp}/x_####.exr"], r"plume\.nvol: frame 18 lies outside the asset's frames"),
    (R + ["--frames", "22-24", "-o", "{tmp}/x_####.png"], r"frame 24 lies outside the asset's frames 20-23"),
    (R + ["--frames", "20-2x", "-o", "{tmp}/x_####.png"], r"--frames '20-2x': '20-2x' is not A, A-B"),
    (R + ["--frames", "20-21", "--time", "20", "-o", "{tmp}/x_####.png"], "give either --time or --frames"),
    (R + ["--time", "20", "-o", "{tmp}/x_####.png"], r"--time renders one image; give a file name without"),
    (["render", "{smoke}", "--frames", "20-21", "-o", "{tmp}/x_####.png"],
     r"needs a sequence asset \(\.nvol\), not a volume file"),
    (R + ["--frames", "20-21", "-o", "{tmp}/no/x_####.png"], r"directory .*no does not exist"),
    (D + ["--frames", "20-23", "-o", "{tmp}/x.npy"], r"x\.npy: --frames needs an output pattern like x_####\.npy"),
    (["decode", "{one}", "--frames", "0-3", "-o", "{tmp}/x_####.npy"], r"one\.nvol: --frames needs a sequence asset"),
    (D + ["--frames", "23-30:7", "-o", "{tmp}/x_####.npy"], r"plume\.nvol: frame 30 lies outside"),
    (D + ["--frames", "20-21", "-o", "{tmp}/x_####.txt"], r"x_0020\.txt: unknown volume file extension"),
])
def test_frame_mistakes_are_one_line_errors(plume, shared_data, tmp_path, capsys, argv, message):
    one = random_asset(tmp_path / "one.nvol")
    fill = {"plume": str(plume), "one": str(one), "tmp": str(tmp_path),
            "smoke": str(shared_data / SMOKE.replace("####", "0020"))}
    code, out, err = run(capsys, *[a.format(**fill) for a in argv])
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("neuvol: error: ") and re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.nvol"]  # nothing written


@pytest.mark.parametrize("ext", [".npy", ".vdb", ".raw"])
def test_decode_frames_resumes(plume, tmp_path, capsys, ext):
    pattern = tmp_path / f"d_####{ext}"
    files = [tmp_path / f"d_{n:04d}{ext}" for n in range(20, 24)]
    res = ["--resolution", "16", "24", "16"]
    code, out, _ = run(capsys, "decode", plume, "--frames", "20-23", "-o", pattern, *res, "--json")
    rec = json.loads(out)
    assert code == 0 and statuses(rec) == {n: "decoded" for n in range(20, 24)}
    assert rec["times"] == [20.0, 21.0, 22.0, 23.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [p.name for p in files]  # no staging folders left
    raw = {"shape": (16, 24, 16), "dtype": "float32"} if ext == ".raw" else {}
    whole, data = files[2].read_bytes(), np.array(read_volume(files[2], **raw).data)  # a copy: it may be mapped
    files[1].unlink()
    files[2].write_bytes(whole[: len(whole) // 2])
    kept = stamps([files[0], files[3]])
    code, out, _ = run(capsys, "decode", plume, "--frames", "20-23", "-o", pattern, *res)
    lines = out.splitlines()
    assert code == 0 and [line.split(": ")[1].split(" ")[0] for line in lines[:4]] == \
        ["skipped", "decoded", "decoded", "skipped"]
    assert "(replaced: truncated" in lines[2]
    assert lines[4] == f"{pattern}: 4 frames (20-23): 2 decoded, 2 skipped (already done), 16x24x16 float32"
    assert stamps([files[0], files[3]]) == kept
    assert np.array_equal(read_volume(files[2], **raw).data, data)  # (the bytes may differ: a VDB holds a UUID)
    # another dtype or resolution is not the same decode; --overwrite writes everything
    code, out, _ = run(capsys, "decode", plume, "--frames", "23", "-o", pattern, *res[:3], "20", "--json")
    assert code == 0 and statuses(json.loads(out)) == {23: "decoded"}
    code, out, _ = run(capsys, "decode", plume, "--frames", "20-23", "-o", pattern, *res, "--json")
    assert code == 0 and statuses(json.loads(out)) == {20: "skipped", 21: "skipped", 22: "skipped", 23: "decoded"}
    code, out, _ = run(capsys, "decode", plume, "--frames", "20-23", "-o", pattern, *res, "--json", "--overwrite")
    assert code == 0 and json.loads(out)["decoded"] == 4


def test_decoded_file_problem_names_what_is_wrong(plume, tmp_path, capsys):
    from neuvol.core.asset.format import load_asset

    asset = load_asset(plume)
    assert run(capsys, "decode", plume, "--time", "21", "-o", tmp_path / "a.vdb")[0] == 0
    assert run(capsys, "decode", plume, "--time", "21", "-o", tmp_path / "a.npy", "--dtype", "uint8")[0] == 0
    dims = tuple(asset.dims)
    world = box_index_to_world(asset, dims)
    assert decoded_file_problem(tmp_path / "a.vdb", dims, "float32", world) is None
    assert decoded_file_problem(tmp_path / "a.vdb", dims, "float64", world) == "a float32 grid, not float64"
    small = (dims[0] // 2, dims[1] // 2, dims[2] // 2)
    assert "lattice" in decoded_file_problem(tmp_path / "a.vdb", small, "float32", box_index_to_world(asset, small))
    assert decoded_file_problem(tmp_path / "a.npy", dims, "uint8", world) is None
    text = "x".join(map(str, dims))
    assert decoded_file_problem(tmp_path / "a.npy", dims, "float32", world) == f"{text} uint8, not {text} float32"
    assert "does not exist" in decoded_file_problem(tmp_path / "b.npy", dims, "uint8", world)


def test_image_problem_finds_every_cut_and_the_wrong_kind(tmp_path):
    rng = np.random.default_rng(1)
    rgba = rng.random((24, 40, 4)).astype(np.float32)
    save_exr(tmp_path / "a.exr", rgba, rng.random((24, 40)).astype(np.float32))
    save_png(tmp_path / "a.png", rgba)
    for name in ("a.exr", "a.png"):
        whole = (tmp_path / name).read_bytes()
        assert image_problem(tmp_path / name, 40, 24) is None
        assert image_problem(tmp_path / name, 24, 40) == "40x24, not 24x40"
        cut = tmp_path / f"cut{name[1:]}"
        for n in list(range(0, len(whole), 97)) + [len(whole) - 1]:
            cut.write_bytes(whole[:n])
            assert image_problem(cut, 40, 24) is not None, (name, n)
    save_exr(tmp_path / "nz.exr", rgba)  # no depth: not what render writes
    assert image_problem(tmp_path / "nz.exr", 40, 24) == "EXR lacks channel Z"
    from PIL import Image

    Image.new("RGB", (40, 24)).save(tmp_path / "rgb.png")
    assert image_problem(tmp_path / "rgb.png", 40, 24) == "PNG is RGB, not RGBA"


def test_a_gpu_renderer_is_built_once_and_given_each_frames_time(plume, tmp_path, capsys):
    """The renderer (here a stand-in GPU backend) is made once for the range; each frame only
    passes its own time, and a frame equals that backend's `--time` render."""
    from neuvol.core.evaluation.evaluator import AssetField
    from neuvol.core.render.cpu_renderer import render
    from support.backends import fake_backend

    made, times = [], []

    class Recorder:
        def __init__(self, asset):
            made.append(asset)
            self.asset = asset

        def render(self, camera, tf, settings, box, time):
            times.append(time)
            return render(AssetField(self.asset, time), camera, tf, settings, box)

    with fake_backend(renderer=Recorder) as name:
        code, out, _ = run(capsys, "render", plume, "--frames", "20-23", "-o", tmp_path / "g_####.exr", *SIZE,
                           "--device", name, "--json")
        assert code == 0 and json.loads(out)["backend"] == name
        assert len(made) == 1 and times == [20.0, 21.0, 22.0, 23.0]
        code, _, _ = run(capsys, "render", plume, "--time", "22", "-o", tmp_path / "t.exr", *SIZE, "--device", name)
    assert code == 0 and np.array_equal(load_exr(tmp_path / "t.exr")[0], load_exr(tmp_path / "g_0022.exr")[0])
