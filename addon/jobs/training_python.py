"""The Python that trains: which interpreter, what the extension hands it, and what it can do.

Training needs PyTorch, which Blender's Python lacks, so it runs in the *Training Python* of the
preferences (Blender's own when that is empty). That interpreter needs Python 3.11, torch and
numpy; numba and llvmlite, which the CPU evaluator needs too, and constriction, which writes the
asset's coded grids, come from the extension's bundled wheels: Blender imports them from its
extensions' site-packages, which another interpreter does not see, so the training process is
handed exactly those folders (`HANDED`). OpenVDB is not
needed there: VDB sources are handed over as `.npz` files written with Blender's own OpenVDB
(`training_input.py`).

Whether an interpreter can train is asked of that interpreter (`core.environment`, run there
with what it would be handed), never decided by comparing paths: a venv built on the base
interpreter that runs Blender resolves to the same file yet has other packages. The answer takes
a few seconds (importing torch), so the preferences' *Check Training Python* runs it on a worker
thread and *Train* runs it in the job's preparation; answers are kept per interpreter file.
"""
from __future__ import annotations

import importlib.util
import os
import sys
import threading
from pathlib import Path

import bpy

from ..package import ROOT_DIR, ROOT_PACKAGE, preferences
from .training_process import check_python

HANDED = ("numba", "llvmlite", "constriction")
SETUP_HINT = ("Set Preferences › Add-ons › neuvol › Training Python to a Python 3.11 with torch and numpy "
              "(docs/blender.md, Training Python)")

_reports: dict[tuple, object] = {}
_retry: set[tuple] = set()  # failed answers: asked again next time
_checks: dict[str, threading.Thread] = {}
_lock = threading.Lock()


def interpreter() -> str:
    """The configured Training Python as an absolute path, else Blender's own interpreter."""
    prefs = preferences()
    configured = bpy.path.abspath(prefs.python_path) if prefs is not None and prefs.python_path else ""
    return os.path.normpath(configured) if configured else sys.executable


def handed_modules() -> dict[str, str]:
    """{module: folder it is imported from here} for HANDED, as the training process gets them."""
    found = {}
    for name in HANDED:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            found[name] = str(Path(next(iter(spec.submodule_search_locations))).parent)
    return found


def _key(python: str) -> tuple:
    try:
        stat = os.stat(python)
    except OSError:
        return (python, None)
    return (python, stat.st_mtime_ns, stat.st_size)


def check(python: str, handed: dict[str, str], refresh: bool = False):
    """The `core.environment.Report` of `python` (blocking: call it off the UI thread)."""
    key = _key(python)
    with _lock:
        if not refresh and key in _reports and key not in _retry:
            return _reports[key]
        _retry.discard(key)
    report = check_python(python, ROOT_DIR, ROOT_PACKAGE, handed)
    with _lock:
        _reports[key] = report
        if not report.can_train:  # shown until the next check, which asks again (torch may be installed by then)
            _retry.add(key)
    return report


def last_report(python: str):
    """The answer already known for `python`, or None."""
    with _lock:
        return _reports.get(_key(python))


def start_check(python: str, handed: dict[str, str]) -> threading.Thread:
    """Check `python` again on a worker thread (the preferences' button); returns the thread."""
    with _lock:
        running = _checks.get(python)
        if running is not None and running.is_alive():
            return running
        thread = threading.Thread(target=check, args=(python, handed, True), daemon=True)
        _checks[python] = thread
    thread.start()
    return thread


def checking(python: str) -> bool:
    with _lock:
        thread = _checks.get(python)
    return thread is not None and thread.is_alive()


def unregister() -> None:
    """Drop every answer, so a re-enabled extension asks again."""
    with _lock:
        _reports.clear()
        _retry.clear()
