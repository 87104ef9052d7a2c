"""Shared fixtures: the real data in ../shared/data, read in place, never copied into the repo."""
from pathlib import Path

import pytest

from support.requirements import CI, require

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data relative to the repo root (skipped where it is absent, a failure in CI)."""
    require(SHARED.is_dir(), f"shared data at {SHARED}")
    return SHARED


def pytest_terminal_summary(terminalreporter):
    skipped = len(terminalreporter.stats.get("skipped", []))
    terminalreporter.write_line(f"neuvol: {skipped} test(s) skipped" + (" (CI=true: a missing requirement fails instead)"
                                                                          if CI else ""))
