"""The `neuvol` command line: compress, decode, info, evaluate (+ render, compare-render,
cuda-check, check from their own modules).

An input containing a frame slot (`smoke_####.vdb`, `smoke_%04d.vdb`) or naming a directory is a
sequence; times (`--time`, `--frames`) are the source's own frame numbers.

User mistakes (NeuvolError) print one line `neuvol: error: ...` and exit 2 without a traceback;
nothing is written unless the whole command succeeded, except that an output pattern
(`decode`/`render -o out_####.ext`) gets each frame on its own (`run_frames`), so a rerun resumes.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .. import environment
from ..asset.format import load_asset, save_asset
from ..backends import PointSampler, device_help, devices
from ..errors import NeuvolError
from ..evaluation.metrics import max_abs_error, mse, psnr, psnr_from_mse
from ..train.distributed import from_environment
from ..train.events import Done, Phase
from ..train.snapshots import SnapshotWriter, snapshot_path
from ..volume.files import DTYPES, read_volume
from ..volume.sequence import is_sequence, parse_frames, place_in_box, read_sequence, scan_sequence
from ..volume.volume import Volume
from . import cuda, render
from .arguments import add_compress_parser, add_frames_argument, add_volume_arguments, compress_settings
from .frames import check_time, frame_outputs, frames_summary, is_frame_pattern, run_frames
from .progress import JsonLines, ProgressBar


def _read(path: str, args) -> Volume:
    return read_volume(path, shape=tuple(args.shape) if args.shape else None, dtype=args.dtype,
                       byteorder=args.byteorder, grid=args.grid)


def _is_sequence(path: str, args) -> bool:
    return is_sequence(path) or args.frames is not None


def _sequence_options(path: str, args) -> dict:
    """The frames and reader options of a sequence argument, checked (scan and read take both)."""
    if not is_sequence(path):
        raise NeuvolError(f"{path}: --frames needs a frame pattern (name_####.vdb or name_%04d.vdb) or a directory")
    return {"frames": parse_frames(args.frames) if args.frames is not None else None,
            "shape": tuple(args.shape) if args.shape else None, "dtype": args.dtype,
            "byteorder": args.byteorder, "grid": args.grid}


def _scan_sequence(path: str, args, group=None):
    """A sequence to stream frames from (core/volume/sequence.SequenceBox): nothing held whole."""
    return scan_sequence(path, group=group, **_sequence_options(path, args))


def _read_sequence(path: str, args, box=None):
    return read_sequence(path, box=box, **_sequence_options(path, args))


def _print(args, record: dict, text: str) -> None:
    print(json.dumps(record, indent=2) if args.json else text)


# -- compress ------------------------------------------------------------------------------------
def cmd_compress(args) -> int:
    # numba and, for training, torch: `neuvol info` and the other commands start without them
    from ..pipeline.compress import compress, compress_sequence

    out = Path(args.output)
    if out.suffix.lower() != ".nvol":
        raise NeuvolError(f"{out}: the output must end in .nvol")
    if not out.parent.exists():
        raise NeuvolError(f"{out}: directory {out.parent} does not exist")
    group = from_environment(args.device)  # started by torchrun: one process of several
    reporter = {"bar": ProgressBar(), "jsonl": JsonLines(), "none": None}[args.progress]
    if (args.progress == "bar" and (args.json or not sys.stderr.isatty())) or (group is not None and not group.leader):
        reporter = None
    on_phase = reporter.phase if reporter is not None else None
    sequence = _is_sequence(args.input, args)
    settings = compress_settings(args, sequence)
    if not sequence:
        if on_phase is not None:
            on_phase(Phase("load", args.input))
        volume = _read(args.input, args)
    else:
        if on_phase is not None:
            on_phase(Phase("scan", f"{args.input}: box, value range and size of every frame, one at a time"))
        volume = _scan_sequence(args.input, args, group)
    snapshot = None
    if args.snapshot_every > 0 and (group is None or group.leader):
        snapshot = SnapshotWriter(snapshot_path(out), args.snapshot_every)
    with stop_requests(stdin=args.progress == "jsonl") as stopping:
        try:
            if sequence:
                if args.progress == "bar" and not args.json:
                    f = volume.frames
                    print(f"{volume.source}: {len(f)} frames ({f[0]}-{f[-1]}) in a "
                          f"{'x'.join(map(str, volume.dims))} box, {volume.nbytes} voxel bytes; a keyframe every "
                          f"{settings.keyframe_every}, training on every {settings.train_every}", file=sys.stderr)
                result = compress_sequence(volume, settings, progress=reporter, should_stop=stopping,
                                           snapshot=snapshot, on_phase=on_phase, group=group)
            else:
                result = compress(volume, settings, progress=reporter, should_stop=stopping, snapshot=snapshot,
                                  on_phase=on_phase, group=group)
            if result is None:  # a process other than rank 0 of a distributed run: rank 0 saves
                return 0
            if on_phase is not None:
                on_phase(Phase("save", str(out)))
            save_asset(result.asset, out)
        finally:
            if reporter is not None:
                reporter.close()
            if snapshot is not None:
                snapshot.remove()
            if group is not None:
                group.close()
        done = Done.from_summary(result.summary(), str(out), args.input)
        summary = done.record()
        if args.progress == "jsonl":
            JsonLines().emit(done)
        elif args.json:
            print(json.dumps(summary, indent=2))
        else:
            frames = "" if result.frames is None else \
                f" pooled over {len(result.frames)} frames ({summary['trained_frames']} trained, {len(result.asset.keyframes)} keyframes)"
            ci = result.evaluation.get("psnr_db_ci95")
            interval = f" (95% interval {ci[0]:.2f}-{ci[1]:.2f}, subsampled)" if ci else ""
            print(f"{out}: {summary['asset_bytes']} bytes, ratio 1:{result.ratio:.1f}, PSNR {result.psnr_db:.2f} dB"
                  f"{interval}{frames}, {result.epochs} epochs in {result.train_seconds:.0f} s ({result.stopped}), "
                  f"peak memory {result.memory['peak_resident_bytes'] / (1 << 20):.0f} MiB")
    return 0


STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGBREAK") if hasattr(signal, name))
"""What asks a training run to stop early: Ctrl-C, a kill, and on Windows CTRL_BREAK_EVENT (what
Blender's Cancel sends a child in its own process group)."""


@contextmanager
def stop_requests(stdin: bool = False):
    """Within the block, STOP_SIGNALS ask training to stop early (the yielded function tells);
    the best model is still evaluated, saved and reported. Requests after the first are ignored
    until the command ends, so pressing Cancel or Ctrl-C twice can never lose the model. With
    `stdin` (the JSON-lines protocol) a `stop` line on stdin asks too: a program's request that
    works the same on every OS (Windows has no SIGINT for a child)."""
    requested = []

    def on_signal(signum, frame):
        if requested and sys.stderr.isatty():
            print("neuvol: stopping: saving the best model first", file=sys.stderr)
        requested.append(signum)

    def read_stdin():
        for line in sys.stdin:
            if line.strip() == "stop":
                requested.append("stdin")

    if stdin and not sys.stdin.isatty():
        threading.Thread(target=read_stdin, daemon=True).start()
    old = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}
    try:
        yield lambda: bool(requested)
    finally:
        # After a stop the command only returns: a late repeat (a fast stop saves within the
        # 50 ms between two presses) must not turn its success into death by signal.
        for s, handler in old.items():
            signal.signal(s, signal.SIG_IGN if requested else handler)


# -- info / decode / evaluate ----------------------------------------------------------------------
def _asset_summary(path: str, asset) -> dict:
    h = asset.header
    q = h.get("quality", {})
    t = h.get("training", {})
    src = h.get("source", {})
    size = Path(path).stat().st_size
    return {
        "file": path,
        "asset_bytes": size,
        "original_bytes": src.get("bytes"),
        "ratio": round(src["bytes"] / size, 3) if src.get("bytes") else None,
        "psnr_db": q.get("psnr_db"),
        "max_abs_error": q.get("max_abs_error"),
        "train_seconds": t.get("seconds"),
        "epochs": t.get("epochs"),
        "dims": list(asset.dims),
        "value_range": list(asset.value_range),
        "voxel_size": [float(v) for v in np.linalg.norm(asset.index_to_world[:3, :3], axis=0)],
        "keyframes": asset.keyframes,
        "sequence": h.get("sequence"),
        "network": asset.config.to_dict(),
        "source": src,
        "training": t,
        "latent_coding": h.get("latent_coding"),
        "format_version": asset.format_version,
        "created": h.get("created"),
    }


def _sequence_lines(s: dict) -> list[str]:
    seq = s.get("sequence")
    if not seq:
        return []
    f, k = seq["frames"], s["keyframes"]
    return [f"  sequence  {len(f)} frames {f[0]}-{f[-1]}, {len(seq['trained'])} trained, time encoding "
            f"{s['network']['time_encoding']}, keyframes at {', '.join(f'{t:g}' for t in k)}"]


def _latent_line(asset) -> list[str]:
    c = asset.header.get("latent_coding")
    if not isinstance(c, dict) or c.get("method") != "rate":
        line = "  latent    8-bit min/max per channel"
    else:
        line = (f"  latent    rate-trained, {c.get('bits_per_value')} coded bits per value (target "
                f"{c.get('target_bits_per_value')}), step {c.get('step')}")
    search = c.get("search") if isinstance(c, dict) else None
    if isinstance(search, dict) and search.get("proxies"):
        tried = ", ".join(_proxy_text(p) for p in search["proxies"] if isinstance(p, dict))
        line += f"; chosen by search of {tried}"
    return [line]


def _proxy_name(proxy: dict) -> str:
    bits = "plain" if proxy.get("bits") is None else f"{proxy.get('bits')} b"
    return f"{bits}/{proxy['features']}F" if "features" in proxy else bits


def _proxy_text(proxy: dict) -> str:
    text = f"{_proxy_name(proxy)} {proxy.get('psnr_db')} dB"
    if proxy.get("continued_db") is not None:  # a finalist's second fit (core/pipeline/rd_search.py)
        text += f" (final fit; its curve continued: {proxy['continued_db']} dB)"
    return text


def cmd_info(args) -> int:
    asset = load_asset(args.asset)
    s = _asset_summary(args.asset, asset)
    n = s["network"]
    text = "\n".join([
        f"{args.asset}: neuvol asset, {s['asset_bytes']} bytes",
        f"  volume    {s['dims'][0]}x{s['dims'][1]}x{s['dims'][2]} from {s['source'].get('name') or '?'} "
        f"({s['source'].get('dtype', '?')}, {s['original_bytes']} bytes), ratio 1:{s['ratio']}",
        f"  quality   PSNR {s['psnr_db']} dB, max abs error {s['max_abs_error']}",
        f"  network   {n['hidden_layers']}x{n['channels']} {n['activation']}, latent grid "
        f"{'x'.join(map(str, n['latent_res']))}x{n['latent_features']}, {len(s['keyframes'])} keyframe(s)",
    ] + _latent_line(asset) + [
        f"  training  {s['epochs']} epochs, {s['train_seconds']} s ({s['training'].get('stopped', '?')})",
    ] + _sequence_lines(s))
    _print(args, s, text)
    return 0


def _decode_outputs(args, asset, out: Path) -> list[tuple[Path, float | None]]:
    """(file, time) to write: one volume, one at --time, or one per frame of --frames or of the
    asset's source frames when the output is a frame pattern."""
    pattern = is_frame_pattern(out)
    if args.time is not None and args.frames is not None:
        raise NeuvolError("give either --time or --frames, not both")
    if args.time is not None:
        check_time(asset, args.time)
        if pattern:
            raise NeuvolError(f"{out}: --time writes one volume; give a file name without a frame slot")
        return [(out, args.time)]
    if args.frames is None and not pattern:
        if len(asset.keyframes) > 1:
            raise NeuvolError(f"{args.asset}: a sequence asset needs --time T, or an output pattern like "
                              f"out_####.vdb (optionally with --frames A-B)")
        return [(out, None)]
    return frame_outputs(asset, args.asset, out, args.frames)


def _sampler(asset, device: str):
    """The point sampler for --device, telling on stderr when it is not the one asked for."""
    return PointSampler(asset, device, notify=lambda m: print(f"neuvol: {m}", file=sys.stderr))


def cmd_decode(args) -> int:
    # numba: the evaluator's kernels load with the first command that decodes
    from ..evaluation.to_files import box_index_to_world, check_outputs, decoded_file_problem, write_decoded

    asset = load_asset(args.asset)
    dims = tuple(args.resolution) if args.resolution else tuple(asset.dims)
    out = Path(args.output)
    outputs = _decode_outputs(args, asset, out)
    dtype = args.dtype or ("float32" if out.suffix.lower() == ".vdb" else asset.header.get("source", {}).get("dtype", "float32"))
    record = {"output": str(out), "dims": list(dims), "dtype": dtype}
    if is_frame_pattern(out):  # frame by frame, resumable (a farm task's share of the frames)
        check_outputs([p for p, _ in outputs])
        to_world = box_index_to_world(asset, dims)
        sampler = None  # built once, at the first frame to write (none when every frame is done)

        def make(path: Path, time: float) -> None:
            nonlocal sampler
            if sampler is None:
                sampler = _sampler(asset, args.device)
            write_decoded(asset, [(path, time)], dims, dtype=dtype, sampler=sampler)

        done = run_frames(args, outputs, lambda p: decoded_file_problem(p, dims, dtype, to_world), make, "decoded")
        record.update(files=[str(p) for p, _ in outputs], times=[t for _, t in outputs], **done)
        _print(args, record, frames_summary(out, done, "decoded") + f", {dims[0]}x{dims[1]}x{dims[2]} {dtype}")
        return 0
    write_decoded(asset, outputs, dims, dtype=dtype, sampler=_sampler(asset, args.device))
    if outputs[0][1] is not None:
        record["files"] = [str(out)]
        record["times"] = [outputs[0][1]]
    at = f" at time {outputs[0][1]:g}" if outputs[0][1] is not None else ""
    _print(args, record, f"{out}: {dims[0]}x{dims[1]}x{dims[2]} {dtype}{at}")
    return 0


def _sizes_record(path: str, asset, source_bytes: int, lo: float, hi: float) -> dict:
    """The part of an `evaluate` record that is not the error: sizes, ratio, training, range."""
    size = Path(path).stat().st_size
    s = _asset_summary(path, asset)
    return {"ratio": round(source_bytes / size, 3), "asset_bytes": size, "original_bytes": source_bytes,
            "train_seconds": s["train_seconds"], "epochs": s["epochs"], "data_range": [lo, hi]}


def cmd_evaluate(args) -> int:
    from ..evaluation.evaluator import decode  # numba: loaded by the commands that decode

    asset = load_asset(args.asset)
    if _is_sequence(args.reference, args):
        return _evaluate_sequence(args, asset)
    if args.time is not None:
        check_time(asset, args.time)
    elif len(asset.keyframes) > 1:
        raise NeuvolError(f"{args.asset}: a sequence asset is evaluated against a frame pattern, or against "
                          f"one frame with --time T")
    volume = _read(args.reference, args)
    if args.time is not None:
        volume = place_in_box(volume, asset.dims, asset.index_to_world)
    if tuple(volume.dims) != tuple(asset.dims):
        raise NeuvolError(f"{args.reference}: dims {volume.dims} differ from the asset's {tuple(asset.dims)}")
    ref = volume.data.astype(np.float32)
    lo, hi = float(ref.min()), float(ref.max())
    decoded = decode(asset, time=args.time, sampler=_sampler(asset, args.device))
    record = {"psnr_db": round(psnr(ref, decoded, hi - lo), 3), "max_abs_error": max_abs_error(ref, decoded),
              **_sizes_record(args.asset, asset, volume.nbytes, lo, hi)}
    _print(args, record, f"{args.asset} vs {args.reference}: PSNR {record['psnr_db']:.2f} dB, max abs error "
                         f"{record['max_abs_error']:.4g}, ratio 1:{record['ratio']:.1f}")
    return 0


def _evaluate_sequence(args, asset) -> int:
    """PSNR per frame and pooled over frames (mean MSE first), over the frames' data range."""
    from ..evaluation.evaluator import decode  # numba: loaded by the commands that decode

    if args.time is not None:
        raise NeuvolError("--time evaluates one frame file; against a sequence every frame is evaluated at its own number")
    seq = _read_sequence(args.reference, args, box=(tuple(asset.dims), asset.index_to_world))
    for n, path in zip(seq.frames, seq.paths):
        check_time(asset, float(n), "frame", f"{path}: ")
    lo, hi = seq.value_range()
    rng = hi - lo
    trained = set((asset.header.get("sequence") or {}).get("trained", []))
    frames, total, worst = [], 0.0, 0.0
    sampler = _sampler(asset, args.device)
    for i, n in enumerate(seq.frames):
        ref = seq.data[i].astype(np.float32)
        decoded = decode(asset, time=float(n), sampler=sampler)
        m = mse(ref, decoded)
        e = max_abs_error(ref, decoded)
        total += m
        worst = max(worst, e)
        frames.append({"frame": n, "psnr_db": round(psnr_from_mse(m, rng), 3), "max_abs_error": e,
                       "trained": n in trained})
    record = {"psnr_db": round(psnr_from_mse(total / len(frames), rng), 3),
              "mean_frame_psnr_db": round(float(np.mean([f["psnr_db"] for f in frames])), 3),
              "max_abs_error": worst, **_sizes_record(args.asset, asset, seq.nbytes, lo, hi), "frames": frames}
    lines = [f"  frame {f['frame']:5d}: PSNR {f['psnr_db']:6.2f} dB{'' if f['trained'] else '  (not trained)'}"
             for f in frames]
    lines.append(f"{args.asset} vs {args.reference}: PSNR {record['psnr_db']:.2f} dB pooled over "
                 f"{len(frames)} frames, max abs error {worst:.4g}, ratio 1:{record['ratio']:.1f}")
    _print(args, record, "\n".join(lines))
    return 0


# -- parser --------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="neuvol", description="Compress volumes into fV-SRN neural assets and render them.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    add_compress_parser(sub).set_defaults(func=cmd_compress)

    i = sub.add_parser("info", help="describe an asset")
    i.add_argument("asset")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_info)

    d = sub.add_parser("decode", help="decode an asset to a dense volume (.raw, .npy, .vdb)")
    d.add_argument("asset")
    d.add_argument("-o", "--output", required=True)
    d.add_argument("--resolution", type=int, nargs=3, metavar=("X", "Y", "Z"), help="default: the source dims")
    d.add_argument("--dtype", choices=tuple(DTYPES), help="default: the source dtype (float32 for .vdb)")
    d.add_argument("--time", type=float, help="sequence assets: source frame number, fractions in between")
    d.add_argument("--frames", metavar="A-B[:STEP]",
                   help="sequence assets: frames to write to an output pattern like out_####.vdb (default: all); "
                        "frames already written whole are skipped")
    d.add_argument("--overwrite", action="store_true",
                   help="with a frame pattern: write every frame, even those already done")
    d.add_argument("--device", choices=devices(), default="auto", help=device_help())
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_decode)

    e = sub.add_parser("evaluate", help="PSNR and max error of an asset against the original volume or sequence")
    e.add_argument("asset")
    e.add_argument("reference")
    e.add_argument("--device", choices=devices(), default="auto", help=device_help())
    e.add_argument("--json", action="store_true")
    e.add_argument("--time", type=float, help="sequence asset against one frame file: its source frame number")
    add_frames_argument(e)
    add_volume_arguments(e)
    e.set_defaults(func=cmd_evaluate)

    render.add_commands(sub)
    cuda.add_commands(sub)
    environment.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NeuvolError as e:
        print(f"neuvol: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("neuvol: interrupted", file=sys.stderr)
        return 130

