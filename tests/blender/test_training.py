"""The training subprocess plumbing (addon/jobs/training_process.py), driven against a fake CLI that speaks
the real protocol; no Blender needed."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from support.blender import fake_training_command
from neuvol.addon.jobs.training_process import (TrainingJob, child_environment, cli_command, format_phase,
                                                format_progress)
from neuvol.addon.jobs.worker import JobError, WorkerJob
from neuvol.core.train.events import Phase, Progress


def fake(*extra: str, source: str = "vol.raw", output: str) -> list[str]:
    return fake_training_command(output, *extra, source=source)


def test_format_progress_shows_epoch_psnr_and_eta():
    text = format_progress(Progress(epoch=3, epochs=40, loss=0.1, psnr_db=31.24, elapsed_s=5, eta_s=75, fraction=0.075))
    assert text == "epoch 3/40 · 31.2 dB · ETA 1 min 15 s"


def test_phases_other_than_training_show_in_the_status_line():
    """Scan, load, evaluate and save have no epochs: the status says what the child is doing."""
    assert format_phase(Phase("scan")) == "reading the frames…"
    assert format_phase(Phase("evaluate")) == "measuring quality…"
    job = TrainingJob([])
    job._apply(Progress(epoch=2, epochs=4, loss=0.1, psnr_db=20.0, elapsed_s=1.0, eta_s=1.0, fraction=0.5))
    job._apply(Phase("evaluate", "60 frames"))
    assert job.status == "measuring quality…" and job.fraction == 0.5


def test_job_reports_progress_then_done(tmp_path):
    out = tmp_path / "a.nvol"
    seen = []
    job = TrainingJob(fake(output=str(out))).start()
    result = job.wait(interval=0.01, on_progress=lambda j: seen.append((j.fraction, j.status)))
    assert result.epochs == 5 and result.output == str(out)
    assert out.read_bytes() == b"fake asset after 5 epochs"
    assert [f for f, _ in seen] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert seen[-1][1].startswith("epoch 5/5 · 25.0 dB")
    assert job.fraction == 1.0 and not job.running and job.error is None


def test_cancel_stops_early_and_still_gets_the_saved_model(tmp_path):
    out = tmp_path / "a.nvol"
    job = TrainingJob(fake("--epochs", "100000", "--delay", "0.01", output=str(out))).start()
    deadline = time.time() + 30
    while job.last_progress is None and time.time() < deadline:
        job.poll()
        time.sleep(0.01)
    assert job.last_progress is not None
    job.cancel()
    result = job.wait(interval=0.01)
    assert result.stopped == "cancelled" and result.epochs < 100000
    assert job.cancelled and out.is_file()


def test_user_error_becomes_the_clis_one_line_message(tmp_path):
    job = TrainingJob(fake(source="bad.raw", output=str(tmp_path / "a.nvol"))).start()
    with pytest.raises(JobError, match=r"^bad\.raw: not a volume$"):
        job.wait(interval=0.01)


def test_a_crash_without_done_is_an_error_with_its_status():
    job = TrainingJob([sys.executable, "-c", "import sys; print('boom', file=sys.stderr); sys.exit(3)"]).start()
    with pytest.raises(JobError, match="status 3.*boom"):
        job.wait(interval=0.01)


def fake_package(root: Path, module: str, source: str) -> Path:
    """A package at `root` with `core/<module>.py` holding `source`: what the bootstrap starts."""
    (root / "core").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "core" / "__init__.py").write_text("")
    (root / "core" / f"{module}.py").write_text(source)
    return root


@pytest.mark.parametrize("package", ["neuvol", "bl_ext.user_default.neuvol"])
def test_bootstrap_binds_the_package_name_to_any_directory(tmp_path, package):
    """Inside Blender the package is bl_ext.<repo>.neuvol in a folder maybe not named neuvol; the
    subprocess must use the same name (numba's kernel cache refers to it)."""
    root = fake_package(tmp_path / "not_named_neuvol", "cli",
                        "import json, sys\nfrom . import __name__ as pkg\n"
                        "print(json.dumps({'event': 'done', 'package': pkg, 'file': __file__, 'argv': sys.argv[1:]}))\n")
    out = subprocess.run(cli_command(sys.executable, root, ["compress", "x.raw"], package), capture_output=True,
                         text=True, check=True).stdout
    event = json.loads(out)
    assert event["package"] == f"{package}.core"
    assert event["file"] == str(root / "core" / "cli.py")
    assert event["argv"] == ["compress", "x.raw"]


def test_handed_modules_fill_gaps_only(tmp_path):
    """The child gets a handed module it lacks, from the folder named; its own modules win."""
    from neuvol.addon.jobs.training_process import module_command

    root = tmp_path / "pkg"
    (root / "core").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "core" / "__init__.py").write_text("")
    (root / "core" / "probe.py").write_text(
        "import json, handed_only_here\nprint(json.dumps({'handed': handed_only_here.WHERE, 'json': json.__file__}))\n")
    site = tmp_path / "site"
    site.mkdir()
    (site / "handed_only_here.py").write_text("WHERE = 'site'\n")
    (site / "json.py").write_text("raise ImportError('the handed json must never shadow the real one')\n")
    out = subprocess.run(module_command(sys.executable, root, "core.probe", [], "neuvol",
                                        {"handed_only_here": str(site), "json": str(site)}),
                         capture_output=True, text=True, check=True).stdout
    event = json.loads(out)
    assert event["handed"] == "site" and str(site) not in event["json"]


def test_the_bootstraps_neighbours_never_shadow_a_module(tmp_path):
    """The bootstrap is run by path, so Python puts addon/jobs/ first on sys.path: its neighbours
    (addon/jobs/worker.py, addon/jobs/training_python.py, ...) must not become top-level modules there."""
    from neuvol.addon.jobs.training_process import BOOTSTRAP, module_command

    root = fake_package(tmp_path / "pkg", "probe",
                        "import importlib.util, json, sys\n"
                        "print(json.dumps({'worker': importlib.util.find_spec('worker') is not None, "
                        "'path': sys.path}))\n")
    assert (BOOTSTRAP.parent / "worker.py").is_file()
    out = subprocess.run(module_command(sys.executable, root, "core.probe", []), capture_output=True, text=True,
                         check=True).stdout
    seen = json.loads(out)
    assert not seen["worker"] and str(BOOTSTRAP.parent) not in seen["path"]


def test_check_python_reports_what_the_interpreter_imports(tmp_path):
    from neuvol.addon.jobs.training_process import check_python
    from neuvol.core.environment import PYTHON

    root = Path(__file__).resolve().parents[2]
    here = check_python(sys.executable, root)
    assert here.can_train and here.torch and here.numba and here.python.startswith(".".join(map(str, PYTHON)))
    missing = check_python(str(tmp_path / "python"), root)
    assert not missing.can_train and missing.summary() == f"cannot train: {tmp_path / 'python'}: no such program"
    broken = tmp_path / "broken"
    broken.write_text("#!/bin/sh\necho 'this is not python' >&2\nexit 7\n")
    broken.chmod(0o755)
    report = check_python(str(broken), root)
    assert report.summary() == f"cannot train: {broken} exited with status 7: this is not python"


def test_a_program_that_cannot_start_is_an_error_not_a_hang(tmp_path):
    job = TrainingJob([str(tmp_path / "no-such-python")], prepare=lambda should_stop: None).start()
    with pytest.raises(JobError, match="cannot start .*no-such-python"):
        job.wait(interval=0.01)


def test_the_training_child_gets_a_minimal_environment():
    """Blender's PYTHONHOME/PYTHONPATH would point the Training Python at Blender's own standard
    library; BLENDER_* and an add-on's own variables are none of the child's business. (The real
    trainings in test_pipeline.py run with exactly this environment.)"""
    env = child_environment({
        "PATH": "/bin", "HOME": "/home/artist", "PYTHONPATH": "/blender/4.2/python/lib", "PYTHONHOME": "/blender",
        "BLENDER_USER_RESOURCES": "/tmp/x", "CUDA_VISIBLE_DEVICES": "1", "LC_ALL": "C.UTF-8",
        "NEUVOL_CACHE_DIR": "/cache", "NUMBA_CACHE_DIR": "/numba", "SOME_ADDON_TOKEN": "secret"})
    assert env == {"PATH": "/bin", "HOME": "/home/artist", "CUDA_VISIBLE_DEVICES": "1", "LC_ALL": "C.UTF-8",
                   "NEUVOL_CACHE_DIR": "/cache", "NUMBA_CACHE_DIR": "/numba"}


def test_a_worker_hands_work_to_the_thread_that_drives_it():
    """WorkerJob.on_main: what the work hands over runs on the driving thread (in poll() and
    wait()), its result or exception going back to the worker."""
    seen = []

    def record(x):
        seen.append(threading.current_thread())
        if x < 0:
            raise ValueError("negative")
        return 2 * x

    def work(job):
        doubled = job.on_main(record)(21)
        try:
            job.on_main(record)(-1)
        except ValueError as e:
            return doubled, str(e)

    job = WorkerJob(work).start()
    assert job.wait(interval=0.01) == (42, "negative")
    assert seen == [threading.main_thread()] * 2
