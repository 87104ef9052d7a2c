"""The release install: the zip built once per run, the bare environments made on demand
(which Blender series: support/release.py)."""
from __future__ import annotations

import platform

import pytest

from support.release import TIMINGS, release_envs
from support.tools import load_tool


def _platform() -> str:
    machine = platform.machine().lower()
    system = {"linux": "linux", "windows": "windows", "darwin": "macos"}[platform.system().lower()]
    return f"{system}-{'arm64' if machine in ('arm64', 'aarch64') else 'x64'}"


@pytest.fixture(scope="session")
def release_zip(tmp_path_factory):
    """This machine's release zip, as tools/build_extension.py builds it for users."""
    (zip_path,) = load_tool("build_extension").build(tmp_path_factory.mktemp("release"), wheels=True,
                                                     platforms=[_platform()])
    return zip_path


@pytest.fixture(scope="session")
def training_python():
    return release_envs.ensure("train")


def pytest_terminal_summary(terminalreporter):
    for line in TIMINGS:
        terminalreporter.write_line(line)
