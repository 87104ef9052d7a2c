"""Frames of a sequence asset on the command line: checking a time against the asset's frames,
and writing one file per frame of an output pattern (`decode`/`render -o out_####.ext`) so that a
farm can split a frame range over tasks and a rerun resumes (`run_frames`)."""
from __future__ import annotations

import time as clock
from pathlib import Path

from ..errors import NeuvolError
from ..volume.sequence import format_frames, is_sequence, parse_frames, parse_pattern


def check_time(asset, time: float, what: str = "--time", where: str = "") -> None:
    """Times outside the keyframes would silently clamp to the first or last frame: refuse them."""
    keys = asset.keyframes
    if len(keys) == 1:
        raise NeuvolError(f"{what} applies to sequence assets; this asset holds a single volume")
    if not keys[0] <= time <= keys[-1]:
        raise NeuvolError(f"{where}{what} {time:g} lies outside the asset's frames {keys[0]:g}-{keys[-1]:g}")


def is_frame_pattern(out: Path) -> bool:
    """An output name with a frame slot (out_####.exr, out_%04d.vdb): one file per frame."""
    return is_sequence(out) and not Path(out).is_dir()


def frame_outputs(asset, source: str, out: Path, frames: str | None) -> list[tuple[Path, float]]:
    """(file, time) per frame of a frame-pattern output, for `decode` and `render`: the frames of
    --frames, or every source frame of the asset. Refuses an output without a frame slot, a
    single-volume asset and frames outside the asset's keyframes, before anything is written."""
    out = Path(out)
    if not is_frame_pattern(out):
        raise NeuvolError(f"{out}: --frames needs an output pattern like {out.stem}_####{out.suffix}")
    if len(asset.keyframes) == 1:
        what = "--frames" if frames is not None else "a frame pattern"
        raise NeuvolError(f"{source}: {what} needs a sequence asset; this asset holds a single volume")
    if frames is not None:
        numbers = parse_frames(frames)
    else:
        seq = asset.header.get("sequence") or {}
        numbers = seq.get("frames") or list(range(int(asset.keyframes[0]), int(asset.keyframes[-1]) + 1))
    for n in numbers:
        check_time(asset, float(n), "frame", f"{source}: ")
    p = parse_pattern(out)
    return [(p.path(n), float(n)) for n in numbers]


def run_frames(args, outputs: list[tuple[Path, float]], problem, make, made: str) -> dict:
    """Write each (file, time) of a frame-pattern output on its own, so a farm can split a range
    over tasks and a rerun resumes: a file that is already whole (`problem(path)` is None) is
    skipped unless --overwrite; any other is written by `make(path, time)` (atomically: a killed
    task never leaves a partial frame under its name). Prints a line per frame as it goes (not
    with --json) and returns the record: per frame its status (`made` or "skipped") and counts."""
    frames = []
    for path, t in outputs:
        entry = {"frame": int(t), "file": str(path)}
        why = "missing" if not path.exists() else ("overwritten" if args.overwrite else problem(path))
        if why is None:
            entry["status"] = "skipped"
            line = f"{path}: skipped (already done)"
        else:
            start = clock.perf_counter()
            make(path, t)
            entry.update(status=made, seconds=round(clock.perf_counter() - start, 4))
            if why != "missing":
                entry["replaced"] = why
            note = "" if why == "missing" else " (overwritten)" if why == "overwritten" else f" (replaced: {why})"
            line = f"{path}: {made} in {entry['seconds']:.2f} s{note}"
        frames.append(entry)
        if not args.json:
            print(line, flush=True)
    return {"frames": frames, made: sum(f["status"] == made for f in frames),
            "skipped": sum(f["status"] == "skipped" for f in frames)}


def frames_summary(out: Path, record: dict, made: str) -> str:
    """The last line of a frame-pattern command."""
    numbers = [f["frame"] for f in record["frames"]]
    return (f"{out}: {len(numbers)} frame{'s' * (len(numbers) != 1)} ({format_frames(numbers)}): "
            f"{record[made]} {made}, {record['skipped']} skipped (already done)")
