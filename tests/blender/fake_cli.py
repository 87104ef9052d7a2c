"""A stand-in for `neuvol.core.cli compress ... --progress jsonl`: the real CLI's arguments
(core/cli/arguments.py) and events (core/train/events.py), without the training.

It lets the subprocess, progress and cancel plumbing be tested in milliseconds: one progress line
per "epoch" (--epochs, default 5, of --delay seconds each), a `stop` line on stdin (or
SIGINT/SIGTERM) stops early, and it always ends with `Done` after writing the output file
("fake asset after N epochs"). An input whose name contains "bad" fails like a user error.
With --snapshot-every and --snapshot-from ASSET it leaves a copy of that real asset as the
training snapshot (NAME.training.nvol) after the first epoch and removes it at the end, as the
real CLI does.
With --frames (A-B or A,B,...) it reports a sequence: training frames in every progress line (every
--train-every-th), the frame count and keyframes (every --keyframe-every-th and the last) in "done".
"""
import argparse
import os
import shutil
import signal
import sys
import threading
import time

from neuvol.core.cli.arguments import add_compress_parser
from neuvol.core.train.events import Done, Phase, Progress, to_line

stop = False


def _stop(signum, frame):
    global stop
    stop = True


def _stop_on_stdin():
    global stop
    for line in sys.stdin:
        if line.strip() == "stop":
            stop = True


def main():
    compress = add_compress_parser(argparse.ArgumentParser().add_subparsers(dest="command", required=True))
    compress.add_argument("--delay", type=float, default=0.01)
    compress.add_argument("--snapshot-from")
    args = compress.parse_args(sys.argv[2:])  # after "compress"
    epochs, every, train_every = args.epochs or 5, args.keyframe_every or 10, args.train_every or 1
    snapshot = args.output[:-len(".nvol")] + ".training.nvol" if args.snapshot_from else None
    if "bad" in args.input:
        print(f"neuvol: error: {args.input}: not a volume", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    threading.Thread(target=_stop_on_stdin, daemon=True).start()
    print("a stray line that is not JSON", flush=True)
    frames = _frames(args.frames) if args.frames else [0]
    keys = frames[::every] + ([frames[-1]] if (len(frames) - 1) % every else [])
    trained = sorted(set(frames[::train_every]) | set(keys))
    sequence = {"frames": len(frames), "keyframes": keys} if args.frames else {}
    done_epochs = 0
    for phase in ("load", "train"):
        print(to_line(Phase(phase)), flush=True)
    for epoch in range(1, epochs + 1):
        if stop:
            break
        time.sleep(args.delay)
        done_epochs = epoch
        if snapshot and epoch == 1:
            shutil.copyfile(args.snapshot_from, snapshot + ".tmp")
            os.replace(snapshot + ".tmp", snapshot)
        print(to_line(Progress(epoch, epochs, 1.0 / epoch, 20.0 + epoch, epoch * args.delay,
                               (epochs - epoch) * args.delay, epoch / epochs, len(trained))), flush=True)
    for phase in ("evaluate", "save"):
        print(to_line(Phase(phase)), flush=True)
    with open(args.output, "wb") as f:
        f.write(b"fake asset after %d epochs" % done_epochs)
    if snapshot and os.path.exists(snapshot):
        os.remove(snapshot)
    print(to_line(Done(args.output, args.input, psnr_db=20.0 + done_epochs, ratio=args.ratio or 0.0, asset_bytes=10,
                       original_bytes=1000, train_seconds=done_epochs * args.delay, epochs=done_epochs,
                       stopped="cancelled" if stop else "epochs", **sequence)), flush=True)
    return 0


def _frames(text: str) -> list[int]:
    """'A-B[:STEP]' parts separated by commas (what format_frames writes; non-negative frames)."""
    out = []
    for part in text.split(","):
        span, _, step = part.partition(":")
        a, _, b = span.partition("-")
        out.extend(range(int(a), int(b or a) + 1, int(step or 1)))
    return out


if __name__ == "__main__":
    sys.exit(main())
