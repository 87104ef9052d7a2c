"""Every file neuvol keeps goes through one atomic writer: whole or not at all, with the
permissions `open()` would give, and a one-line error naming the file."""
from __future__ import annotations

import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.asset.format import load_asset, save_asset
from neuvol.core.util.atomic import atomic_write, atomic_write_bytes
from neuvol.core.errors import NeuvolError
from neuvol.core.render.image_files import save_exr
from neuvol.core.render.transfer import TransferFunction, save_tf
from neuvol.core.volume.files import write_volume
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
    assert offenders == ["core/evaluation/to_files.py"]  # moves a finished set of files into place, all or none


# A child `neuvol compress` that freezes itself (SIGSTOP) at one point of saving its asset, so the
# test can SIGKILL it exactly there rather than at a lucky moment: a small asset's save takes
# microseconds, far less than any polling interval. Only os.replace and Path.write_bytes are wrapped
# (for the temporary beside the target alone); neuvol's own code runs unchanged.
FREEZE_WHILE_SAVING = r"""
import os, pathlib, runpy, signal, sys
stage, target = sys.argv[1], os.path.basename(sys.argv[2])
del sys.argv[1:3]
ours = lambda p: os.path.basename(str(p)).startswith("." + target + ".")
freeze = lambda: os.kill(os.getpid(), signal.SIGSTOP)
write_bytes, replace = pathlib.Path.write_bytes, os.replace

def wrapped_write(self, data):
    if ours(self) and stage in ("created", "half"):
        if stage == "half":
            with open(self, "wb") as f:
                f.write(data[: len(data) // 2])
        freeze()
    return write_bytes(self, data)

def wrapped_replace(src, dst, *args, **kwargs):
    if ours(src) and stage == "written":
        freeze()
    replace(src, dst, *args, **kwargs)
    if ours(src) and stage == "replaced":
        freeze()

pathlib.Path.write_bytes, os.replace = wrapped_write, wrapped_replace
sys.argv[0] = "neuvol"
runpy.run_module("neuvol.core.cli", run_name="__main__")
"""
SMALL_COMPRESS = ["--ratio", "5", "--epochs", "1", "--channels", "16", "--layers", "1", "--threads", "1",
                  "--device", "cpu", "--progress", "none"]


def _kill_while_saving(stage: str, source: Path, target: Path, log: Path) -> None:
    """Run the freezing child until it stops at `stage`, then SIGKILL it (fails if it never gets there)."""
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-c", FREEZE_WHILE_SAVING, stage, str(target), "compress",
                                 str(source), "-o", str(target), *SMALL_COMPRESS],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    deadline = time.monotonic() + 300
    try:
        while True:
            pid, status = os.waitpid(proc.pid, os.WUNTRACED | os.WNOHANG)
            if pid and os.WIFSTOPPED(status):
                break
            if pid:  # reaped here, so Popen must not signal that pid any more
                proc.returncode = os.waitstatus_to_exitcode(status)
                pytest.fail(f"compress ended ({proc.returncode}) without reaching {stage!r}: {log.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"compress never reached {stage!r} in 300 s: {log.read_text()[-2000:]}")
            time.sleep(0.02)
    finally:
        if proc.returncode is None:
            proc.kill()  # SIGKILL: no handler, no cleanup, no finally in the child
            proc.wait()


@pytest.mark.parametrize("stage", ["created", "half", "written", "replaced"])
def test_compress_killed_while_saving_keeps_the_previous_asset(tmp_path, shared_data, stage):
    """`neuvol compress -o P` SIGKILLed during its save: P is the previous asset byte for byte until
    the rename, the complete new one after it, never a mix; the temporary it leaves is a hidden
    file beside P that the next compress to P neither trips over nor mistakes for P."""
    from neuvol.core.cli import main

    source = shared_data / "volumes" / "fuel_64x33x32_uint8.raw"
    target = tmp_path / "fuel.nvol"
    save_asset(make_asset(), target)
    old = target.read_bytes()
    _kill_while_saving(stage, source, target, tmp_path / "child.log")
    strays = [p.name for p in tmp_path.glob(".fuel.nvol.*.tmp")]
    now = load_asset(target)  # loads either way
    if stage == "replaced":
        assert target.read_bytes() != old and now.dims == (64, 33, 32) and strays == []
    else:
        assert target.read_bytes() == old
        assert len(strays) == 1  # the kill did land inside the save
    assert main(["compress", str(source), "-o", str(target), *SMALL_COMPRESS]) == 0
    assert load_asset(target).dims == (64, 33, 32)
    assert [p.name for p in tmp_path.glob(".fuel.nvol.*.tmp")] == strays  # the new save used its own temporary
