"""`neuvol render` / `compare-render` through argparse, on a random asset and a real volume."""
import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.asset.format import Asset, LatentGrid, save_asset
from neuvol.core.cli.render import add_commands
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError
from neuvol.core.render.image_files import load_exr, load_png

FUEL = Path(__file__).resolve().parents[1] / "../shared/data/volumes/fuel_64x33x32_uint8.raw"


def parser():
    p = argparse.ArgumentParser(prog="neuvol")
    add_commands(p.add_subparsers(dest="command", required=True))
    return p


def run(argv):
    args = parser().parse_args(argv)
    return args.func(args)


def random_asset(path, dims=(20, 16, 12)):
    cfg = NetworkConfig(channels=16, hidden_layers=2, latent_features=16, latent_res=(4, 4, 4))
    rng = np.random.default_rng(0)
    weights = [(rng.standard_normal((o, i)) / np.sqrt(i)).astype(np.float16) for o, i in cfg.layer_shapes()]
    biases = [(0.1 * rng.standard_normal(o)).astype(np.float16) for o, _ in cfg.layer_shapes()]
    biases[-1][:] = 0.5
    grid = LatentGrid.quantise(rng.standard_normal((16, 4, 4, 4)).astype(np.float32))
    save_asset(Asset(cfg, weights, biases, [grid], [0.0], (0.0, 1.0), dims), path)
    return path


def test_render_asset_to_exr_and_png(tmp_path, capsys):
    asset = random_asset(tmp_path / "a.nvol")
    out = tmp_path / "a.exr"
    assert run(["render", str(asset), "-o", str(out), "--width", "24", "--height", "16", "--tf", "smoke",
                "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["width"] == 24 and report["samples"] > 0 and report["coverage"] > 0.3
    rgba, depth = load_exr(out)
    assert rgba.shape == (16, 24, 4) and depth.shape == (16, 24) and rgba[..., 3].max() > 0
    png = tmp_path / "a.png"
    assert run(["render", str(asset), "-o", str(png), "--width", "24", "--height", "16", "--mode", "iso",
                "--iso", "0.5", "--gradient", "adjoint", "--ortho"]) == 0
    assert load_png(png).shape == (16, 24, 4)


def test_render_with_camera_matrices_from_a_file(tmp_path):
    asset = random_asset(tmp_path / "a.nvol")
    view = np.eye(4)
    view[:3, 3] = [-10.0, -8.0, -40.0]  # box of 20x16x12 centred in front of the camera
    n, f = 0.1, 100.0  # OpenGL perspective, 53 degrees
    proj = [[2.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, (f + n) / (n - f), 2 * f * n / (n - f)], [0, 0, -1, 0]]
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"view_matrix": view.tolist(), "projection_matrix": proj}))
    out = tmp_path / "m.exr"
    assert run(["render", str(asset), "-o", str(out), "--camera", str(cam), "--width", "16", "--height", "16"]) == 0
    rgba, _ = load_exr(out)
    assert rgba[8, 8, 3] > 0 and rgba[0, 0, 3] == 0
    cam.write_text("{}")
    with pytest.raises(NeuvolError, match="view_matrix"):
        run(["render", str(asset), "-o", str(out), "--camera", str(cam)])


def test_user_mistakes_raise_neuvol_errors(tmp_path):
    with pytest.raises(NeuvolError, match="no such file"):
        run(["render", str(tmp_path / "missing.nvol"), "-o", str(tmp_path / "x.png")])
    with pytest.raises(NeuvolError, match="exr or .png"):
        run(["render", str(tmp_path / "missing.nvol"), "-o", str(tmp_path / "x.jpg")])
    with pytest.raises(NeuvolError, match="no such transfer function"):
        run(["render", str(tmp_path / "a.nvol"), "-o", str(tmp_path / "x.png"), "--tf", "nonexistent"])


def test_render_volume_and_compare_with_itself(tmp_path, capsys):
    out = tmp_path / "fuel.png"
    assert run(["render", str(FUEL), "-o", str(out), "--width", "32", "--height", "32"]) == 0
    assert load_png(out)[..., 3].max() > 0
    capsys.readouterr()
    # sanity only (both sides take the same path): identical inputs are a perfect match
    assert run(["compare-render", str(FUEL), str(FUEL), "--views", "2", "--width", "24", "--height", "24",
                "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["views"]) == 2 and summary["min_ssim"] == pytest.approx(1.0)


def test_compare_render_tells_a_matching_render_from_a_wrong_one(tmp_path, capsys):
    """An asset against its own decode goes through two different renderers (the marcher
    evaluating the network, and trilinear lookups in a voxel grid) and must match closely; the
    decode flipped along x or z, what an axis-order bug in either renderer looks like, must not.
    Measured: 34-37 dB and SSIM >= 0.987 per view, against 17-20 dB and SSIM <= 0.74 flipped."""
    from neuvol.core.cli import main
    from neuvol.core.volume.files import read_volume, write_volume

    asset = random_asset(tmp_path / "a.nvol")
    assert main(["decode", str(asset), "-o", str(tmp_path / "d.npz"), "--device", "cpu"]) == 0
    dense = read_volume(tmp_path / "d.npz")
    for axis in (0, 2):  # (Z, Y, X) data
        write_volume(tmp_path / f"flip{axis}.npz", np.flip(dense.data, axis).copy(), index_to_world=dense.index_to_world)
    capsys.readouterr()

    def compare(volume):
        assert run(["compare-render", str(asset), str(volume), "--views", "4", "--width", "32", "--height", "32",
                    "--json"]) == 0
        return json.loads(capsys.readouterr().out)

    good = compare(tmp_path / "d.npz")
    assert good["mean_psnr"] > 30 and good["min_ssim"] > 0.95
    for axis in (0, 2):
        wrong = compare(tmp_path / f"flip{axis}.npz")
        assert wrong["mean_psnr"] < 25 and wrong["min_ssim"] < 0.85, axis


def test_device_choice_falls_back_to_the_cpu_with_a_reason(tmp_path, capsys, monkeypatch):
    """Without a usable GPU: auto renders on the CPU and says why; --device cuda is a user error."""
    import neuvol.core.backends.cuda_driver as driver

    monkeypatch.setattr(driver, "cuda_status", lambda: (False, "no NVIDIA driver: libcuda.so not found"))
    asset = random_asset(tmp_path / "a.nvol")
    out = tmp_path / "a.png"
    assert run(["render", str(asset), "-o", str(out), "--width", "8", "--height", "8"]) == 0
    assert "rendering on the CPU (no NVIDIA driver: libcuda.so not found)" in capsys.readouterr().err
    assert out.exists()
    with pytest.raises(NeuvolError, match="cuda requested but not usable: no NVIDIA driver"):
        run(["render", str(asset), "-o", str(tmp_path / "b.png"), "--device", "cuda"])
    assert run(["render", str(asset), "-o", str(tmp_path / "c.png"), "--device", "cpu", "--width", "8",
                "--height", "8"]) == 0
    assert "rendering on the CPU" not in capsys.readouterr().err


def test_the_emulated_device_is_a_device_of_the_cli(tmp_path, capsys):
    """`--device cuda-emulator` runs the CUDA kernels on the CPU: the same picture as the CPU path."""
    from neuvol.core.cli import commands
    from neuvol.core.backends import cuda_emulator
    from support.requirements import require

    require(cuda_emulator.emulator_status()[0], cuda_emulator.emulator_status()[1])
    asset = random_asset(tmp_path / "a.nvol")
    gpu, cpu = tmp_path / "gpu.exr", tmp_path / "cpu.exr"
    common = ["--width", "24", "--height", "16", "--tf", "fire", "--json"]
    assert run(["render", str(asset), "-o", str(gpu), "--device", "cuda-emulator", *common]) == 0
    assert json.loads(capsys.readouterr().out)["backend"] == "cuda-emulator"
    assert run(["render", str(asset), "-o", str(cpu), "--device", "cpu", *common]) == 0
    from neuvol.core.render.image_metrics import psnr

    assert psnr(load_exr(cpu)[0], load_exr(gpu)[0]) >= 40
    assert commands.main(["decode", str(asset), "-o", str(tmp_path / "d.npy"), "--device", "cuda-emulator"]) == 0
    assert commands.main(["decode", str(asset), "-o", str(tmp_path / "c.npy"), "--device", "cpu"]) == 0
    from neuvol.core.volume.files import read_volume

    d, c = read_volume(tmp_path / "d.npy").data, read_volume(tmp_path / "c.npy").data
    assert np.abs(d - c).max() <= 1e-2  # a random latent grid, rougher than a trained one (8-bit texture weights)
