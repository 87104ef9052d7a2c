"""Training progress for a terminal (a one-line bar on stderr) or a program (JSON lines on stdout,
the protocol of core/train/events.py, which the Blender add-on reads from its training process)."""
from __future__ import annotations

import sys

from ..train.events import Event, Phase, Progress, to_line


def _clock(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 60}:{s % 60:02d}"


class ProgressBar:
    def __init__(self, stream=sys.stderr, width: int = 28):
        self.stream = stream
        self.width = width
        self.tty = stream.isatty()
        self.open_line = False

    def __call__(self, p: Progress) -> None:
        filled = int(round(self.width * p.fraction))
        bar = "#" * filled + "-" * (self.width - filled)
        line = (f"[{bar}] {100 * p.fraction:5.1f}% epoch {p.epoch} loss {p.loss:.5f} "
                f"PSNR~{p.psnr_db:5.2f} dB  {_clock(p.elapsed_s)} elapsed, ETA {_clock(p.eta_s)}")
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        self.stream.flush()
        self.open_line = self.tty

    def phase(self, p: Phase) -> None:
        self.close()
        self.stream.write(f"neuvol: {p.phase}" + (f": {p.detail}" if p.detail else "") + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.open_line:
            self.stream.write("\n")
            self.stream.flush()
            self.open_line = False


class JsonLines:
    def __init__(self, stream=sys.stdout):
        self.stream = stream

    def __call__(self, p: Progress) -> None:
        self.emit(p)

    def phase(self, p: Phase) -> None:
        self.emit(p)

    def emit(self, event: Event) -> None:
        self.stream.write(to_line(event) + "\n")
        self.stream.flush()

    def close(self) -> None:
        pass
