"""The release zip as an artist installs it, in each supported Blender (PyPI bpy with only numpy),
trained by a torch-only Training Python: tests/install/release_session.py does the session and
checks each step; this test runs it and checks what it reports."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from support.release import SERIES, TIMINGS, release_envs
from support.requirements import require

pytestmark = [pytest.mark.install, pytest.mark.slow]  # minutes per Blender: CI's full run has it

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[2] / "shared" / "data"
STEPS = ["start", "install", "preferences", "raw", "vdb", "reload", "render", "decode", "sequence", "production", "end"]


@pytest.mark.parametrize("series", SERIES)
def test_release_zip_in_blender(series, release_zip, training_python, tmp_path):
    require(DATA.is_dir(), f"shared data at {DATA}")
    python = release_envs.ensure(f"blender-{series}")
    out = tmp_path / "session"
    out.mkdir()
    run = subprocess.run([str(python), str(HERE / "release_session.py"), "--zip", str(release_zip),
                          "--training-python", str(training_python), "--data", str(DATA), "--out", str(out)],
                         capture_output=True, text=True, timeout=900)
    steps = {}
    for line in run.stdout.splitlines():
        if line.startswith('{"step"'):
            record = json.loads(line)
            steps[record.pop("step")] = record
    failed = {k: v for k, v in steps.items() if "error" in v}
    assert not failed, "\n".join(f"{k}: {v['error']}\n{v.get('traceback', '')}" for k, v in failed.items())
    assert list(steps) == STEPS, f"exit {run.returncode}; steps {list(steps)}; stderr: {run.stderr[-2000:]}"
    assert run.returncode == 0

    assert steps["start"]["blender"].startswith(release_envs.BLENDERS[series])
    assert steps["install"]["numba"] == "0.68.1" and steps["install"]["openexr"] == "3.5.3"
    # PyPI's bpy 4.2 has no OpenVDB Python module (Blender 4.2 itself has pyopenvdb); 4.5+ do.
    assert steps["install"]["openvdb"] is (series != "4.2")
    assert bool(steps["install"]["notes"]) is (series == "4.2")
    assert "torch 2.13.0" in steps["preferences"]["train"]["summary"]
    assert steps["raw"]["psnr_db"] > 25 and steps["raw"]["original_shown"] is (series != "4.2")
    if series == "4.2":
        assert "skipped" in steps["vdb"] and "skipped" in steps["decode"] and steps["sequence"]["source"] == ".raw"
    else:
        assert steps["vdb"]["psnr_db"] > 15 and steps["sequence"]["decoded_frames"] == 4
    assert steps["render"]["alpha_max"] > 0.05
    total = sum(v.get("seconds", 0) for v in steps.values())
    TIMINGS.append(f"neuvol release install, Blender {steps['start']['blender']}: {total:.0f} s ("
                   + ", ".join(f"{k} {v['seconds']:.1f}" for k, v in steps.items() if "seconds" in v) + ")")
