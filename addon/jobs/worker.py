"""A piece of long work (render, decode, sequence scan) on a worker thread, watched like training.

`WorkerJob` has the interface `addon/jobs/__init__.py` drives for every kind of job, the training process
(`training.TrainingJob`) included: `start()`, `poll()`, `running`, `fraction`, `status`,
`result`, `error`, `cancel()`, `close()`, `wait()`. The work function never touches bpy (what it
needs is read on the main thread before it starts); it reports with `job.report(fraction,
status)` and calls `job.check()` where stopping is safe, which raises `Cancelled` once the user
cancelled; what may not run beside Blender's main thread it hands over with `job.on_main(fn)`.
Nothing here imports bpy.
"""
from __future__ import annotations

import queue
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

from ...core.errors import NeuvolError


class JobError(Exception):
    """A job failed; the message is the one line to show the user."""


class Cancelled(Exception):
    """Raised by `WorkerJob.check()` in the work function after the user cancelled."""


@dataclass
class WorkerJob:
    work: Callable[["WorkerJob"], object]
    fraction: float = 0.0
    status: str = "starting"
    result: object = None
    error: str | None = None
    cancelled: bool = False
    inline: bool = False  # run on the calling (main) thread at start(): work on Blender's GPU context
    _thread: threading.Thread | None = field(default=None, repr=False)
    _done: bool = field(default=False, repr=False)
    _calls: queue.SimpleQueue = field(default_factory=queue.SimpleQueue, repr=False)

    def start(self) -> "WorkerJob":
        if self.inline:
            self._run()
            return self
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self.result = self.work(self)
        except Cancelled:
            self.error = "cancelled"
        except NeuvolError as exc:
            self.error = str(exc)
        except Exception as exc:  # noqa: BLE001 - a bug: the job fails with its message, the traceback goes to stderr
            traceback.print_exc()
            self.error = f"failed: {' '.join(str(exc).split()) or type(exc).__name__}"
        finally:
            self._done = True

    @property
    def running(self) -> bool:
        return not self._done

    def report(self, fraction: float, status: str | None = None) -> None:
        self.fraction = min(1.0, max(0.0, float(fraction)))
        if status is not None and not self.cancelled:
            self.status = status

    def check(self) -> None:
        if self.cancelled:
            raise Cancelled

    def on_main(self, fn: Callable) -> Callable:
        """`fn` as the work may call it: run on the thread that drives the job (Blender's main
        thread, in `poll()` and `wait()`) while the worker waits for its result. For what must not
        run beside Blender: OpenVDB writing a file on a worker while Blender pushed an undo step
        segfaulted bpy 5.0.1."""
        def call(*args, **kwargs):
            if self._thread is None or threading.current_thread() is not self._thread:
                return fn(*args, **kwargs)
            done, outcome = threading.Event(), {}
            self._calls.put((lambda: fn(*args, **kwargs), done, outcome))
            done.wait()
            if "error" in outcome:
                raise outcome["error"]
            return outcome["value"]
        return call

    def _run_calls(self) -> None:
        while True:
            try:
                thunk, done, outcome = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                outcome["value"] = thunk()
            except BaseException as exc:  # noqa: BLE001 - raised again on the worker, where it belongs
                outcome["error"] = exc
            finally:
                done.set()

    def poll(self, on_event=None) -> list:
        self._run_calls()
        return []

    def cancel(self) -> None:
        if self.running and not self.cancelled:
            self.cancelled = True
            self.status = "cancelling"

    def kill(self) -> None:
        """Stop as soon as the work checks (a thread cannot be killed; it is a daemon)."""
        self.cancel()

    def close(self) -> None:
        if self.running:
            self.cancel()
        while self._thread is not None and self._thread.is_alive():
            self._run_calls()  # a worker waiting on a hand-over must get its answer to end
            self._thread.join(0.05)

    def wait(self, interval: float = 0.1, on_progress=None):
        """Block until done (an operator's blocking `execute`); returns the result or raises."""
        while self.running:
            self._run_calls()
            if on_progress is not None:
                on_progress(self)
            time.sleep(interval)
        if self.error is not None:
            raise JobError(self.error)
        return self.result
