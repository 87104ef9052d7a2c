"""One thread pool per process for spreading numba kernels over the cores: the kernels release
the GIL, so plain threads run them in parallel (the evaluator's pieces, the trainer's shares of
a batch). One pool, so a process never holds more worker threads than it has cores."""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

_pool: list[ThreadPoolExecutor] = []
_lock = threading.Lock()


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def pool() -> ThreadPoolExecutor:
    with _lock:
        if not _pool:
            _pool.append(ThreadPoolExecutor(max_workers=cores(), thread_name_prefix="neuvol-cpu"))
        return _pool[0]
