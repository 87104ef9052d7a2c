"""What a compress run reports while it works, and its one JSON-lines form.

A run reports a `Phase` as each step begins (scan, load, search, train, evaluate, save), a
`Progress` per epoch (the rate–distortion search's proxies too: `fraction` covers the whole
run) and, on success, one `Done` with its summary. On a terminal core/cli/progress.py draws
them; for a program (`neuvol compress --progress jsonl`, the Blender add-on's training process)
each is one line of JSON on stdout, `{"event": "progress", "epoch": 3, ...}`, written by
`to_line` and read back by `from_line`: this module is the protocol, for writer and reader.
A `stop` line on the process's stdin asks for an early stop (core/cli/commands.py).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

PHASES: dict[str, str] = {
    "scan": "reading the frames",
    "load": "loading",
    "search": "choosing the latent grid's bits per value and features",
    "train": "training",
    "evaluate": "measuring quality",
    "save": "saving",
}
"""Each phase a run goes through, and what it is doing then (the add-on's status line)."""


@dataclass
class Phase:
    """A step of a compress run other than an epoch (training alone is what --time-limit bounds)."""

    phase: str  # one of PHASES
    detail: str = ""

    def describe(self) -> str:
        return PHASES.get(self.phase, self.phase)


@dataclass
class Progress:
    """One epoch: what the CLI's progress bar and the Blender panel show."""

    epoch: int
    epochs: int
    loss: float
    psnr_db: float
    elapsed_s: float
    eta_s: float
    fraction: float
    frames: int = 1  # training frames (1 for a single volume); PSNR is pooled over them


@dataclass
class Done:
    """The run's outcome: the saved asset and its measures (core/pipeline/compress.py's
    CompressResult.summary(); `extra` holds the rest of it: evaluation, memory, per-frame PSNR)."""

    output: str
    input: str
    psnr_db: float
    ratio: float
    asset_bytes: int
    original_bytes: int
    train_seconds: float
    epochs: int
    stopped: str  # "epochs", "time limit" or "cancelled"
    frames: int | None = None  # sequences: source frames
    keyframes: list[float] | None = None
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_summary(cls, summary: dict, output: str, input: str) -> "Done":
        named = {f.name for f in fields(cls)} - {"extra", "output", "input"}
        return cls(output=output, input=input, **{k: v for k, v in summary.items() if k in named},
                   extra={k: v for k, v in summary.items() if k not in named})

    def record(self) -> dict:
        """The flat summary (`neuvol compress --json` prints it)."""
        d = asdict(self)
        return {**{k: v for k, v in d.items() if k != "extra" and v is not None}, **d["extra"]}


Event = Phase | Progress | Done
KINDS: dict[str, type] = {"phase": Phase, "progress": Progress, "done": Done}
_KIND = {cls: kind for kind, cls in KINDS.items()}


def to_line(event: Event) -> str:
    """The JSON line of an event (without the newline)."""
    body = event.record() if isinstance(event, Done) else asdict(event)
    return json.dumps({"event": _KIND[type(event)], **body})


def from_line(line: str) -> Event | None:
    """The event on one line of output, or None for anything else (stray prints, blank lines, a
    line of another program, an event of a newer protocol's kind)."""
    line = line.strip()
    if not line.startswith("{"):
        return None
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return None
    if not isinstance(record, dict) or record.get("event") not in KINDS:
        return None
    kind = KINDS[record.pop("event")]
    try:
        if kind is Done:
            output, input = record.pop("output"), record.pop("input")
            return Done.from_summary(record, output, input)
        names = {f.name for f in fields(kind)}
        return kind(**{k: v for k, v in record.items() if k in names})
    except (KeyError, TypeError):  # a required field missing: not an event of ours
        return None
