"""Every file neuvol keeps goes through one atomic writer: whole or not at all, with the
permissions `open()` would give, and a one-line error naming the file."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from neuvol.core.asset import save_asset
from neuvol.core.atomic import atomic_write, atomic_write_bytes
from neuvol.core.errors import NeuvolError
from neuvol.core.image_io import save_exr
from neuvol.core.transfer import TransferFunction, save_tf
from neuvol.core.volume_io import write_volume
from test_asset import make_asset


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_files_get_the_mode_open_would_give(tmp_path, umask_022):
    """mkstemp's 0600 made assets unreadable to a render farm's other users; 0666 less umask."""
    targets = {
        "v.npy": lambda p: write_volume(p, np.zeros((2, 2, 2), np.float32)),
        "v.npz": lambda p: write_volume(p, np.zeros((2, 2, 2), np.float32)),
        "t.json": lambda p: save_tf(p, TransferFunction(np.array([[0.0, 0, 0, 0, 0], [1.0, 1, 1, 1, 1]]))),
        "i.exr": lambda p: save_exr(p, np.zeros((2, 2, 4), np.float32)),
        "a.nvol": lambda p: save_asset(make_asset(), p),
        "b.bin": lambda p: atomic_write_bytes(p, b"x"),
    }
    for name, write in targets.items():
        write(tmp_path / name)
        assert mode(tmp_path / name) == 0o644, name


def test_a_failing_writer_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "keep.bin"
    path.write_bytes(b"old")

    def fail(tmp):
        tmp.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(NeuvolError, match=r"keep\.bin: could not write \(No space left on device\)$"):
        atomic_write(path, fail)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.bin"]


def test_interrupt_passes_through_and_cleans_up(tmp_path):
    def interrupted(tmp):
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "x.bin", interrupted)
    assert list(tmp_path.iterdir()) == []


def test_bad_targets_are_one_line_errors(tmp_path):
    with pytest.raises(NeuvolError, match="is a directory"):
        atomic_write_bytes(tmp_path, b"x")
    with pytest.raises(NeuvolError, match="directory .*nowhere does not exist"):
        atomic_write_bytes(tmp_path / "nowhere" / "x.bin", b"x")


def test_only_one_atomic_writer_exists():
    """The brief's rule: one way to write a file (there were six, five of them giving 0600)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    offenders = [str(p.relative_to(root)) for folder in ("core", "addon") for p in (root / folder).rglob("*.py")
                 if p.name != "atomic.py" and ("mkstemp" in p.read_text() or "os.replace(" in p.read_text())]
    assert offenders == ["core/decode_io.py"]  # moves a finished set of files into place, all or none
