"""A stand-in for `neuvol.core.cli compress ... --progress jsonl` that speaks the same protocol.

It lets the subprocess, progress and cancel plumbing be tested in milliseconds: one progress line
per "epoch" (EPOCHS of DELAY seconds each), a `stop` line on stdin (or SIGINT/SIGTERM) stops early, and it always ends with
"done" after writing the output file. An input whose name contains "bad" fails like a user error.
With --snapshot-every and --snapshot-from ASSET it leaves a copy of that real asset as the
training snapshot (NAME.training.nvol) after the first epoch and removes it at the end, as the
real CLI does.
With --frames (A-B or A,B,...) it reports a sequence: training frames in every progress line (every
--train-every-th), the frame count and keyframes (every --keyframe-every-th and the last) in "done".
"""
import argparse
import json
import os
import shutil
import signal
import sys
import threading
import time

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
    parser = argparse.ArgumentParser()
    parser.add_argument("command")
    parser.add_argument("input")
    parser.add_argument("-o", "--output", required=True)
    parser.add_argument("--ratio", type=float)
    parser.add_argument("--time-limit", type=float)
    parser.add_argument("--device")
    parser.add_argument("--progress")
    parser.add_argument("--grid")
    parser.add_argument("--frames")
    parser.add_argument("--keyframe-every", type=int, default=10)
    parser.add_argument("--train-every", type=int, default=1)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--delay", type=float, default=0.01)
    parser.add_argument("--snapshot-every", type=float, default=0.0)
    parser.add_argument("--snapshot-from")
    args = parser.parse_args()
    snapshot = args.output[:-len(".nvol")] + ".training.nvol" if args.snapshot_from else None
    if "bad" in args.input:
        print(f"neuvol: error: {args.input}: not a volume", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    threading.Thread(target=_stop_on_stdin, daemon=True).start()
    print("a stray line that is not JSON", flush=True)
    frames = _frames(args.frames) if args.frames else [0]
    keys = frames[::args.keyframe_every] + ([frames[-1]] if (len(frames) - 1) % args.keyframe_every else [])
    trained = sorted(set(frames[::args.train_every]) | set(keys))
    sequence = {"frames": len(frames), "keyframes": keys} if args.frames else {}
    done_epochs = 0
    for phase in ("load", "train"):  # as core/train/trainer.Phase reaches --progress jsonl
        print(json.dumps({"event": "phase", "phase": phase, "detail": ""}), flush=True)
    for epoch in range(1, args.epochs + 1):
        if stop:
            break
        time.sleep(args.delay)
        done_epochs = epoch
        if snapshot and epoch == 1:
            shutil.copyfile(args.snapshot_from, snapshot + ".tmp")
            os.replace(snapshot + ".tmp", snapshot)
        print(json.dumps({"event": "progress", "epoch": epoch, "epochs": args.epochs, "loss": 1.0 / epoch,
                          "psnr_db": 20.0 + epoch, "elapsed_s": epoch * args.delay,
                          "eta_s": (args.epochs - epoch) * args.delay, "fraction": epoch / args.epochs,
                          "frames": len(trained)}), flush=True)
    for phase in ("evaluate", "save"):
        print(json.dumps({"event": "phase", "phase": phase, "detail": ""}), flush=True)
    with open(args.output, "wb") as f:
        f.write(b"fake asset")
    if snapshot and os.path.exists(snapshot):
        os.remove(snapshot)
    print(json.dumps({"event": "done", "psnr_db": 20.0 + done_epochs, "ratio": args.ratio, "asset_bytes": 10,
                      "original_bytes": 1000, "train_seconds": done_epochs * args.delay, "epochs": done_epochs,
                      "output": args.output, "stopped": "cancelled" if stop else "epochs", **sequence}),
          flush=True)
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
