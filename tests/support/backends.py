"""Stand-in GPU backends for tests of the CPU/GPU rule (core/backends): registered in the real
registry ahead of "cuda", so the code under test chooses them as it would choose a GPU."""
from __future__ import annotations

from contextlib import contextmanager

from neuvol.core import backends


@contextmanager
def fake_backend(sampler=None, renderer=None, status=(True, "Fake GPU (sm_90)"), name="fake-gpu"):
    """Register a backend whose sampler/renderer factories (asset -> object) are the given ones."""
    def missing(_asset):
        raise AssertionError(f"{name}: this test gave no factory for it")

    backends.register(backends.Backend(name, name, "a stand-in GPU backend", lambda: status, sampler or missing,
                                       renderer or missing), first=True)
    try:
        yield name
    finally:
        backends.unregister(name)
