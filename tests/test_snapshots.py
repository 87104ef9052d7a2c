"""Training snapshots (core/train/snapshots.py): while training, the network so far is saved beside
the output as an ordinary asset a viewer can render; it is removed once the asset is saved."""
from __future__ import annotations

import numpy as np

from neuvol.core.asset.format import load_asset
from neuvol.core.cli import main
from neuvol.core import CompressSettings, compress
from neuvol.core.evaluation.evaluator import Evaluator
from neuvol.core.train.snapshots import SnapshotWriter, snapshot_path
from neuvol.core.volume.files import read_volume
from support.requirements import require_module
from support.cli import FUEL


def test_snapshot_path_sits_beside_the_output(tmp_path):
    assert snapshot_path(tmp_path / "smoke.nvol") == tmp_path / "smoke.training.nvol"


def test_training_saves_the_network_as_it_learns(shared_data, tmp_path):
    require_module("torch")
    volume = read_volume(shared_data / FUEL)
    seen = []

    class Recording(SnapshotWriter):
        def write(self, asset, epoch):
            super().write(asset, epoch)
            snap = load_asset(self.path)  # a whole asset each time, loadable while training goes on
            seen.append((epoch, snap.header["snapshot"]["epoch"], Evaluator(snap).sample(np.full((1, 3), 0.5, np.float32))))

    writer = Recording(tmp_path / "fuel.training.nvol", every_s=0.0)
    result = compress(volume, CompressSettings(ratio=5, epochs=3, threads=2, seed=1), snapshot=writer)
    assert [(e, h) for e, h, _ in seen] == [(1, 1), (2, 2), (3, 3)]
    final = load_asset(writer.path)
    assert final.bricks is None and final.dims == result.asset.dims
    assert final.config == result.asset.config


def test_the_cli_removes_its_snapshot_when_the_asset_is_saved(shared_data, tmp_path, monkeypatch, capsys):
    require_module("torch")
    from neuvol.core.train import snapshots

    written = []
    real_write = snapshots.SnapshotWriter.write

    def write(self, asset, epoch):
        real_write(self, asset, epoch)
        written.append(self.path.is_file())

    monkeypatch.setattr(snapshots.SnapshotWriter, "write", write)
    out = tmp_path / "fuel.nvol"
    code = main(["compress", str(shared_data / FUEL), "-o", str(out), "--ratio", "5", "--epochs", "2",
                 "--progress", "none", "--snapshot-every", "0.000001"])
    assert code == 0 and written == [True, True]
    assert out.is_file() and not snapshot_path(out).exists()
    # Off by default: no snapshot is written at all.
    written.clear()
    assert main(["compress", str(shared_data / FUEL), "-o", str(out), "--ratio", "5", "--epochs", "1",
                 "--progress", "none"]) == 0
    assert written == []
