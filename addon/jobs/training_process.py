"""Training in a separate process, watched from Blender without blocking it.

Training needs PyTorch, which Blender's Python usually lacks, and takes minutes; so it runs as
`neuvol compress ... --progress jsonl` in the Training Python (`training_python.py`: which one,
what it is handed, what it can do), started through `child_bootstrap.py`. That process reports
the events of core/train/events.py, one JSON line each; a `stop` line on its stdin (or
SIGINT/SIGTERM) makes it stop early, save the best model so far and still report `Done`. Nothing
here imports bpy: the modal operator and the blocking `execute` both drive a `TrainingJob` by
calling `poll()`.
"""
from __future__ import annotations

import json
import os
import queue
import subprocess
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ...core.environment import Report
from ...core.errors import NeuvolError
from ...core.train.events import Done, Event, Phase, Progress, from_line
from .worker import JobError

BOOTSTRAP = Path(__file__).with_name("child_bootstrap.py")

SNAPSHOT_EVERY_S = 3.0  # how often training saves the network so far for the viewport (core/train/snapshots.py)


def module_command(python: str, root: str | os.PathLike, module: str, args: list[str], package: str = "neuvol",
                   handed: dict[str, str] | None = None) -> list[str]:
    """argv that runs `<package>.<module> ARGS` from the package directory `root` in `python`
    (child_bootstrap.py says how)."""
    return [python, str(BOOTSTRAP), str(Path(root).resolve()), package, module, json.dumps(handed or {}), *args]


def cli_command(python: str, root: str | os.PathLike, args: list[str], package: str = "neuvol",
                handed: dict[str, str] | None = None) -> list[str]:
    """argv that runs `<package>.core.cli ARGS` (the `neuvol` command line) in `python`."""
    return module_command(python, root, "core.cli", args, package, handed)


def format_progress(p: Progress) -> str:
    """One status line for an epoch: epoch, training frames of a sequence, PSNR (pooled over
    those frames) and time left."""
    parts = [f"epoch {p.epoch}/{p.epochs}"]
    if p.frames > 1:
        parts.append(f"{p.frames} training frames")
    parts.append(f"{p.psnr_db:.1f} dB")
    parts.append(f"ETA {format_seconds(p.eta_s)}")
    return " · ".join(parts)


def format_phase(p: Phase) -> str:
    """The status line while the process does something other than an epoch."""
    return p.describe() + "…"


def format_seconds(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes} min {secs:02d} s"


CHILD_ENVIRONMENT = ("PATH", "HOME", "USER", "USERNAME", "LOGNAME", "LANG", "LANGUAGE", "TZ", "TMPDIR", "TMP",
                     "TEMP", "SYSTEMROOT", "SYSTEMDRIVE", "WINDIR", "COMSPEC", "PATHEXT", "APPDATA", "LOCALAPPDATA",
                     "USERPROFILE", "PROGRAMDATA", "PROGRAMFILES", "LD_LIBRARY_PATH", "DYLD_LIBRARY_PATH",
                     "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_CACHE_DIR", "NUMBA_NUM_THREADS")
CHILD_PREFIXES = ("LC_", "XDG_", "CUDA_", "NVIDIA_", "NEUVOL_")


def child_environment(environ: dict[str, str]) -> dict[str, str]:
    """What the training child gets of Blender's environment: the OS's own variables, locale,
    caches, threads and GPU selection, and nothing else. Not Blender's PYTHONHOME/PYTHONPATH (which
    would point the Training Python at Blender's own standard library), nor BLENDER_* or whatever
    else Blender or an add-on set for itself."""
    return {k: v for k, v in environ.items() if k in CHILD_ENVIRONMENT or k.startswith(CHILD_PREFIXES)}


@dataclass
class TrainingJob:
    """One training process and what it has reported so far.

    `prepare` (optional) runs on a worker thread before the process starts: checking the
    Training Python and writing hand-over files take seconds to minutes and must not freeze
    Blender; it gets a `should_stop()` to honour a cancel and raises `NeuvolError` for a user
    problem. Reader threads move stdout lines into a queue and collect stderr, so `poll()` never
    blocks and a chatty child never stalls on a full pipe. `close()` ends the job for good and
    runs `cleanup` (removing hand-over files) once.
    """

    command: list[str]
    output: str = ""  # the asset file the process writes (its training snapshots go beside it)
    env: dict[str, str] | None = None
    prepare: Callable[[Callable[[], bool]], None] | None = None
    cleanup: Callable[[], None] | None = None
    fraction: float = 0.0
    status: str = "starting"
    last_progress: Progress | None = None
    result: Done | None = None
    error: str | None = None
    cancelled: bool = False
    _process: subprocess.Popen | None = field(default=None, repr=False)
    _lines: queue.Queue = field(default_factory=queue.Queue, repr=False)
    _stderr: list[str] = field(default_factory=list, repr=False)
    _threads: list[threading.Thread] = field(default_factory=list, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _preparing: threading.Thread | None = field(default=None, repr=False)
    _closed: bool = field(default=False, repr=False)

    def start(self) -> "TrainingJob":
        if self.prepare is None:
            self._launch()
        else:
            self.status = "preparing"
            self._preparing = threading.Thread(target=self._prepare_then_launch, daemon=True)
            self._preparing.start()
        return self

    def _prepare_then_launch(self) -> None:
        try:
            self.prepare(lambda: self.cancelled)
        except NeuvolError as exc:
            self.error = str(exc)
            return
        except Exception as exc:  # noqa: BLE001 - a bug: reported as the job's failure, traceback kept on stderr
            traceback.print_exc()
            self.error = f"preparing the training failed: {' '.join(str(exc).split()) or type(exc).__name__}"
            return
        with self._lock:
            if self.cancelled:
                self.error = "cancelled before training started"
            else:
                self._launch()

    def _launch(self) -> None:
        kwargs = {}
        if os.name == "nt":  # its own process group: a Ctrl+C in Blender's console is not for it
            kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
        self.status = "starting"
        try:
            self._process = subprocess.Popen(
                self.command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True, encoding="utf-8", errors="replace", bufsize=1, env=self.env, **kwargs)
        except OSError as exc:
            self.error = f"cannot start {self.command[0]} ({exc.strerror or exc})"
            return
        for stream, sink in ((self._process.stdout, self._lines.put), (self._process.stderr, self._stderr.append)):
            thread = threading.Thread(target=_pump, args=(stream, sink), daemon=True)
            thread.start()
            self._threads.append(thread)

    @property
    def running(self) -> bool:
        return self.result is None and self.error is None

    def poll(self, on_event=None) -> list[Event]:
        """Take in what the process printed since the last call; return the new events.

        on_event(job, event) runs after each event is applied, so it sees the job as of that event.
        The job ends only once the process has exited and its output is read to the end, so a
        slow reader on a busy machine never loses the final `Done`.
        """
        exited = (self._process is not None and self._process.poll() is not None
                  and not any(t.is_alive() for t in self._threads))
        events = []
        while True:
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                break
            event = from_line(line)
            if event is not None:
                events.append(event)
                self._apply(event)
                if on_event is not None:
                    on_event(self, event)
        if exited and self.running:
            self.error = self._failure_message()
        return events

    def cancel(self) -> None:
        """Ask the process to stop early (a `stop` line on its stdin: the JSON-lines protocol's
        request, the same on every OS); it saves its best model and still reports "done".
        Before the process started, it never starts."""
        with self._lock:
            if not self.running or self.cancelled:  # asked already: the process ignores repeats anyway
                return
            self.cancelled = True
            self.status = "stopping (keeping the best model so far)"
            if self._process is None or self._process.poll() is not None:
                return
            try:
                self._process.stdin.write("stop\n")
                self._process.stdin.flush()
            except OSError:  # it is exiting already
                pass

    def kill(self) -> None:
        """Stop without waiting for a save (Blender is closing or the add-on is unregistered)."""
        with self._lock:
            self.cancelled = True
            if self._process is not None and self._process.poll() is None:
                self._process.kill()
                self._process.wait(timeout=10)

    def close(self) -> None:
        """End the job for good (killing a process still running) and run `cleanup` once."""
        if self.running:
            self.kill()
        if self._preparing is not None:
            self._preparing.join()
        if not self._closed:
            self._closed = True
            if self.cleanup is not None:
                self.cleanup()

    def wait(self, interval: float = 0.1, on_progress=None) -> Done:
        """Block until done (the operator's `execute`); returns the `Done` event or raises."""
        def progress_only(job, event):
            if on_progress is not None and isinstance(event, Progress):
                on_progress(job)

        while self.running:
            self.poll(progress_only)
            if not self.running:
                break
            if self._process is not None and self._process.poll() is None:
                try:
                    self._process.wait(timeout=interval)
                except subprocess.TimeoutExpired:
                    pass
            else:  # not started yet, or exited with output still being read
                time.sleep(interval)
        if self.error is not None:
            raise JobError(self.error)
        return self.result

    def _apply(self, event: Event) -> None:
        if isinstance(event, Progress):
            self.last_progress = event
            self.fraction = min(1.0, max(0.0, float(event.fraction)))
            self.status = format_progress(event)
        elif isinstance(event, Phase) and event.phase != "train":  # training shows its epochs instead
            self.status = format_phase(event)
        elif isinstance(event, Done):
            self.result = event
            self.fraction = 1.0
            self.status = "done"

    def _failure_message(self) -> str:
        code = self._process.returncode
        lines = [line.strip() for line in self._stderr if line.strip()]
        user = [line for line in lines if line.startswith("neuvol: error:")]
        if user:
            return user[-1].removeprefix("neuvol: error:").strip()
        tail = lines[-1] if lines else "no output"
        return f"training process exited with status {code} without finishing: {tail}"


def _pump(stream, sink) -> None:
    for line in stream:
        sink(line)
    stream.close()


def check_python(python: str, root: str | os.PathLike, package: str = "neuvol",
                 handed: dict[str, str] | None = None, timeout: float = 180.0):
    """What `python` can do, as it would train: core.environment's report, run in that
    interpreter with the modules it would be handed. Never raises for a broken interpreter: a
    Python that does not start or answer is a report whose problem says so."""
    command = module_command(python, root, "core.environment", ["--json"], package, handed)
    try:
        done = subprocess.run(command, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              encoding="utf-8", errors="replace", timeout=timeout)
    except FileNotFoundError:
        return Report("?", python, problems={"core": f"{python}: no such program"})
    except OSError as exc:
        return Report("?", python, problems={"core": f"{python}: cannot run it ({exc.strerror or exc})"})
    except subprocess.TimeoutExpired:
        return Report("?", python, problems={"core": f"{python}: no answer within {timeout:.0f} s"})
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = next((line.strip() for line in reversed(done.stderr.splitlines()) if line.strip()), "no output")
        return Report("?", python, problems={"core": f"{python} exited with status {done.returncode}: {tail}"})
    return Report.from_json(lines[-1])
