"""The progress protocol has one owner (core/train/events.py): what the CLI writes with
`to_line` the Blender add-on reads with `from_line`, event for event; anything else on stdout
is not an event."""
from __future__ import annotations

import ast
import io
from pathlib import Path

import neuvol.core

from neuvol.core.cli.progress import JsonLines
from neuvol.core.train.events import PHASES, Done, Phase, Progress, from_line, to_line


def test_every_event_reads_back_as_written():
    events = [Phase("scan", "60 frames"), Phase("train"),
              Progress(epoch=3, epochs=40, loss=0.01, psnr_db=31.2, elapsed_s=5.0, eta_s=60.0, fraction=0.1, frames=4),
              Done("out.nvol", "in.raw", psnr_db=36.5, ratio=100.2, asset_bytes=8000, original_bytes=800000,
                   train_seconds=60.0, epochs=80, stopped="time limit",
                   extra={"memory": {"peak_resident_bytes": 1}, "latent_res": [8, 8, 8]}),
              Done("plume.nvol", "f_####.vdb", psnr_db=30.0, ratio=200.0, asset_bytes=1, original_bytes=2,
                   train_seconds=1.0, epochs=2, stopped="cancelled", frames=60, keyframes=[0.0, 10.0])]
    stream = io.StringIO()
    writer = JsonLines(stream)
    for e in events:
        writer.emit(e)
    assert [from_line(line) for line in stream.getvalue().splitlines()] == events


def test_a_done_line_is_the_flat_summary():
    done = Done.from_summary({"psnr_db": 1.0, "ratio": 2.0, "asset_bytes": 3, "original_bytes": 4,
                              "train_seconds": 5.0, "epochs": 6, "stopped": "epochs", "evaluation": {"samples": 7}},
                             output="o.nvol", input="i.raw")
    assert done.extra == {"evaluation": {"samples": 7}}
    assert done.record() == {"output": "o.nvol", "input": "i.raw", "psnr_db": 1.0, "ratio": 2.0, "asset_bytes": 3,
                             "original_bytes": 4, "train_seconds": 5.0, "epochs": 6, "stopped": "epochs",
                             "evaluation": {"samples": 7}}


def test_other_lines_are_not_events():
    for line in ("Epoch 1 of 10", "", "{", '{"no_event": 1}', '{"event": "progress", ', '{"event": "later_kind"}',
                 '{"event": "progress", "epoch": 1}', "[1, 2]", '"text"'):
        assert from_line(line) is None, line


def test_every_phase_the_pipeline_reports_is_described():
    """Each Phase(...) that core reports (directly, or through core/pipeline/compress.py's _phase)
    names one of PHASES, which the add-on's status line describes."""
    core = Path(neuvol.core.__file__).parent
    named = set()
    for path in core.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            where = {"Phase": 0, "_phase": 1}.get(getattr(node, "func", None) and getattr(node.func, "id", None))
            if isinstance(node, ast.Call) and where is not None and len(node.args) > where:
                arg = node.args[where]
                if isinstance(arg, ast.Constant):
                    named.add(arg.value)
    assert {"scan", "load", "search", "train", "evaluate", "save"} <= named <= set(PHASES), named
    assert to_line(Phase("save", "out.nvol")) == '{"event": "phase", "phase": "save", "detail": "out.nvol"}'
