"""The researcher's example script runs end to end on real smoke frames."""
import subprocess
import sys
from pathlib import Path

import pytest

from support.requirements import require_module

from neuvol.core.volume.files import read_volume

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # a minute: trains, decodes and renders as a researcher would
def test_python_api_example_compresses_decodes_and_renders(shared_data, tmp_path):
    require_module("torch")
    pattern = shared_data / "sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb"
    run = subprocess.run([sys.executable, str(ROOT / "examples/python_api.py"), "--pattern", str(pattern),
                          "--frames", "20-27", "--epochs", "2", "--time", "21.5", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "frame 27:" in run.stdout and "written at time 21.5" in run.stdout
    frame = read_volume(tmp_path / "frame.vdb")
    bad = subprocess.run([sys.executable, str(ROOT / "examples/python_api.py"), "--pattern", str(pattern),
                          "--frames", "20-21", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "budget of" in bad.stderr
    assert frame.data.max() > 0 and (tmp_path / "frame.png").stat().st_size > 1000
