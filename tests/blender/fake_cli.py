"""A stand-in for `neuvol.core.cli compress ... --progress jsonl` that speaks the same protocol.

It lets the subprocess, progress and cancel plumbing be tested in milliseconds: one progress line
per "epoch" (EPOCHS of DELAY seconds each), SIGINT/SIGTERM stop early, and it always ends with
"done" after writing the output file. An input whose name contains "bad" fails like a user error.
"""
import argparse
import json
import signal
import sys
import time

stop = False


def _stop(signum, frame):
    global stop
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
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--delay", type=float, default=0.01)
    args = parser.parse_args()
    if "bad" in args.input:
        print(f"neuvol: error: {args.input}: not a volume", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print("a stray line that is not JSON", flush=True)
    done_epochs = 0
    for epoch in range(1, args.epochs + 1):
        if stop:
            break
        time.sleep(args.delay)
        done_epochs = epoch
        print(json.dumps({"event": "progress", "epoch": epoch, "epochs": args.epochs, "loss": 1.0 / epoch,
                          "psnr_db": 20.0 + epoch, "elapsed_s": epoch * args.delay,
                          "eta_s": (args.epochs - epoch) * args.delay, "fraction": epoch / args.epochs}), flush=True)
    with open(args.output, "wb") as f:
        f.write(b"fake asset")
    print(json.dumps({"event": "done", "psnr_db": 20.0 + done_epochs, "ratio": args.ratio, "asset_bytes": 10,
                      "original_bytes": 1000, "train_seconds": done_epochs * args.delay, "epochs": done_epochs,
                      "output": args.output, "stopped_early": stop}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
