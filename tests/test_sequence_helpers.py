"""What importers need from core before training: a file's sibling frames, a multi-selection's
pattern, frame lists as text, the box of a sequence without its voxels; and decoding frames to
files all or nothing."""
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.evaluation.to_files import box_index_to_world, write_decoded
from neuvol.core.errors import NeuvolError
from neuvol.core.volume.sequence import (files_pattern, format_frames, parse_frames, read_sequence, scan_sequence,
                                     sibling_pattern)
from neuvol.core.volume.files import read_volume
from support.cli import SMOKE


def _touch(folder: Path, *names: str) -> None:
    for name in names:
        (folder / name).write_bytes(b"")


@pytest.mark.parametrize("frames, text", [
    ([1, 2, 3, 7, 9, 11], "1-3,7-11:2"), ([1, 5], "1,5"), ([0, 2, 4, 5], "0-4:2,5"), ([8], "8"), ([-2, -1, 0], "-2-0"),
])
def test_format_frames_round_trips_through_parse_frames(frames, text):
    assert format_frames(frames) == text
    assert parse_frames(text) == frames


def test_sibling_pattern_finds_the_frame_number_not_the_dims(tmp_path):
    _touch(tmp_path, "smoke_0007_64x96x64.vdb", "smoke_0008_64x96x64.vdb", "smoke_0007_64x96x65.vdb")
    p = sibling_pattern(tmp_path / "smoke_0007_64x96x64.vdb")
    assert p is not None and Path(p.text()).name == "smoke_####_64x96x64.vdb"
    _touch(tmp_path, "f_9.vdb", "f_10.vdb", "fuel_64x33x32_uint8.raw", "fuel_64x33x32_uint16.raw")
    assert Path(sibling_pattern(tmp_path / "f_9.vdb").text()).name == "f_#.vdb"  # unpadded numbers
    assert sibling_pattern(tmp_path / "fuel_64x33x32_uint8.raw") is None  # sizes and types are no frames
    assert sibling_pattern(tmp_path / "smoke_0007_64x96x65.vdb") is None


def test_files_pattern_of_a_selection(tmp_path):
    _touch(tmp_path, "a_0001.vdb", "a_0002.vdb", "a_0005.vdb", "a_0009.vdb")
    pattern, frames = files_pattern([tmp_path / "a_0005.vdb", tmp_path / "a_0001.vdb", tmp_path / "a_0002.vdb"])
    assert Path(pattern.text()).name == "a_####.vdb" and frames == [1, 2, 5]
    with pytest.raises(NeuvolError, match="at least two"):
        files_pattern([tmp_path / "a_0001.vdb"])
    _touch(tmp_path, "b_0001.vdb")
    with pytest.raises(NeuvolError, match="one naming pattern|which number"):
        files_pattern([tmp_path / "a_0001.vdb", tmp_path / "b_0001.vdb"])


def test_scan_gives_the_box_read_sequence_uses(shared_data):
    frames = [3, 4, 5, 6]
    seq = read_sequence(shared_data / SMOKE, frames=frames)
    box = scan_sequence(shared_data / SMOKE, frames=frames)
    assert box.frames == frames and box.dims == seq.dims and box.frame_bytes == seq.frame_bytes
    assert box.grid_name == seq.grid_name and box.dtype == seq.data.dtype
    np.testing.assert_allclose(box.normalised_to_world(), seq.normalised_to_world())


def test_write_decoded_writes_every_frame_or_none(tmp_path, monkeypatch):
    from neuvol.core.evaluation import to_files
    from neuvol.core.asset.format import Asset, LatentGrid
    from neuvol.core.model.config import NetworkConfig

    cfg = NetworkConfig(channels=16, hidden_layers=1, latent_features=16, latent_res=(2, 2, 2), time_encoding="latent")
    rng = np.random.default_rng(0)
    weights = [rng.normal(size=(o, i)).astype(np.float16) for o, i in cfg.layer_shapes()]
    biases = [np.zeros(o, np.float16) for o, _ in cfg.layer_shapes()]
    grids = [LatentGrid(rng.integers(0, 255, (16, 2, 2, 2), dtype=np.uint8), np.zeros(16, np.float32),
                        np.ones(16, np.float32)) for _ in range(2)]
    asset = Asset(cfg, weights, biases, grids, [0.0, 2.0], (0.0, 4.0), (5, 4, 3), np.diag([0.5, 0.5, 0.5, 1.0]))
    outputs = [(tmp_path / f"f_{n:04d}.vdb", float(n)) for n in range(3)]
    write_decoded(asset, outputs, normalised=True)
    first = read_volume(outputs[0][0])
    assert 0.0 <= first.data.min() and first.data.max() <= 1.0
    np.testing.assert_allclose(box_index_to_world(asset, asset.dims), asset.index_to_world)  # the source's lattice
    before = [p.read_bytes() for p, _ in outputs]

    calls = []
    real = to_files.write_volume

    def fail_on_third(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 3:
            raise NeuvolError(f"{path}: disk full")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(to_files, "write_volume", fail_on_third)
    with pytest.raises(NeuvolError, match=r"f_0002\.vdb: disk full") as err:
        write_decoded(asset, outputs, dims=(6, 6, 6))
    assert ".neuvol-decode" not in str(err.value)
    assert [p.read_bytes() for p, _ in outputs] == before  # nothing was replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == [p.name for p, _ in outputs]  # no staging left


    monkeypatch.setattr(to_files, "write_volume", real)
    (tmp_path / "taken.vdb").mkdir()
    with pytest.raises(NeuvolError, match=r"taken\.vdb: is a directory"):
        write_decoded(asset, [(tmp_path / "taken.vdb", 0.0)])
    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(to_files.tempfile, "mkdtemp", lambda **_: (_ for _ in ()).throw(PermissionError(13, "Permission denied")))
    with pytest.raises(NeuvolError, match=r"f\.vdb: cannot write into .*locked \(Permission denied\)"):
        write_decoded(asset, [(locked / "f.vdb", 0.0)])
