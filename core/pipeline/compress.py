"""Volume (or sequence) in, asset out: budget → train → quantise → measure, as one call.

The PSNR reported is measured on the quantised asset exactly as it is saved (fp16 weights,
uint8 grids) with the numpy evaluator, not on the float model: at every voxel centre of a
single volume; for a sequence at every source frame, trained or not, pooled over frames (mean
MSE first), on a random subset of voxels unless `full_evaluation` (core/evaluation/quality.py).
Memory is bounded by `memory_limit`: sources stay in their dtype (a .raw or .npy file mapped,
not read) and a long sequence trains from a rotating working set of frames (core/train/working_set.py).
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from ..asset import section_coding
from ..asset.bricks import brick_grid_bytes
from ..asset.format import Asset, LatentGrid, load_asset_bytes
from ..errors import NeuvolError
from ..evaluation.metrics import psnr_from_mse
from ..evaluation.quality import Quality, sequence_quality, volume_quality
from ..model.config import NetworkConfig
from ..util.memory import (STEP_ALLOWANCE, default_limit, mib, network_training_bytes, peak_resident_bytes,
                           resident_bytes)
from ..volume.volume import Volume
from .settings import CompressSettings
from .budget import HEADER_RESERVE, choose_brick, fit_latent_res, fixed_bytes
from ..train.events import Phase
from ..train.settings import RateSettings, TrainSettings
from .rd_search import DEFAULT_BITS, SEARCH_SHARE, Outcome, search

# How far the network may overshoot its voxel-centre values inside a brick (normalised units);
# with none, skipping changed bonsai pixels by up to 1e-2.
NETWORK_BRICK_MARGIN = 4.0 / 255.0


@dataclass
class CompressResult:
    asset: Asset
    asset_bytes: bytes
    psnr_db: float
    max_abs_error: float
    ratio: float
    original_bytes: int
    train_seconds: float
    epochs: int
    stopped: str
    frames: list[dict] | None = None  # sequences: {frame, psnr_db, trained} per source frame
    evaluation: dict = field(default_factory=dict)  # how PSNR was measured (samples, 95 % interval)
    memory: dict = field(default_factory=dict)  # limit, resident frames, peak resident set

    def summary(self) -> dict:
        extra = {}
        if self.frames is not None:
            extra = {"frames": len(self.frames), "keyframes": self.asset.keyframes,
                     "trained_frames": sum(f["trained"] for f in self.frames),
                     "frame_psnr_db": [f["psnr_db"] for f in self.frames]}
        return {
            "psnr_db": round(self.psnr_db, 3),
            "max_abs_error": self.max_abs_error,
            "ratio": round(self.ratio, 3),
            "asset_bytes": len(self.asset_bytes),
            "original_bytes": self.original_bytes,
            "train_seconds": round(self.train_seconds, 2),
            "epochs": self.epochs,
            "stopped": self.stopped,
            "latent_res": list(self.asset.config.latent_res),
            "evaluation": self.evaluation,
            "memory": self.memory,
            **extra,
        }


def target_bytes(settings: CompressSettings, original_bytes: int) -> int | None:
    if settings.ratio is not None:
        if settings.ratio <= 0:
            raise NeuvolError(f"--ratio must be positive, got {settings.ratio}")
        return int(original_bytes / settings.ratio)
    if settings.max_bytes is not None:
        if settings.max_bytes <= 0:
            raise NeuvolError(f"--max-bytes must be positive, got {settings.max_bytes}")
        return int(settings.max_bytes)
    return None


def _source_info(volume: Volume) -> dict:
    info = {"name": Path(volume.source).name if volume.source else "", "dtype": volume.data.dtype.name,
            "bytes": volume.nbytes, "grid": volume.grid_name}
    path = Path(volume.source) if volume.source else None
    if path is not None and path.is_file():
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        info["sha256"] = h.hexdigest()
    return info


def _planes(model, cfg: NetworkConfig) -> list[np.ndarray]:
    """The trained latent table as one float (F, Rz, Ry, Rx) grid per keyframe."""
    rx, ry, rz = cfg.latent_res
    return [k.T.reshape(cfg.latent_features, rz, ry, rx) for k in model.latent.detach().cpu().numpy()]


def build_asset(model, cfg: NetworkConfig, volume: Volume, value_range, header: dict,
                keyframes: list[float] | None = None, step: float | None = None) -> Asset:
    """Quantise a trained torch model into an Asset (fp16 weights, one uint8 grid per keyframe,
    each with its own per-channel range): grids trained with a rate term are rounded to their
    `step`, others quantised between each channel's min and max. `volume` gives the box: a
    Volume or a VolumeSequence."""
    weights = [l.weight.detach().cpu().numpy().astype(np.float16) for l in model.layers]
    biases = [l.bias.detach().cpu().numpy().astype(np.float16) for l in model.layers]
    planes = _planes(model, cfg)
    grids = [LatentGrid.quantise(p) if step is None else LatentGrid.on_steps(p, step) for p in planes]
    asset = Asset(cfg, weights, biases, grids, keyframes or [0.0], value_range, volume.dims,
                  np.asarray(volume.index_to_world, dtype=np.float64), None, header)
    return asset


def _train_settings(settings: CompressSettings, resident_frames: int | None = None, rate=None, spent: float = 0.0):
    """`spent`: seconds of the time limit the rate–distortion search already took."""
    epochs = settings.epochs or (10**9 if settings.time_limit else 200)
    limit = None if settings.time_limit is None else max(settings.time_limit - spent, 0.05 * settings.time_limit)
    return TrainSettings(epochs=epochs, time_limit=limit, lr=settings.lr,
                         loss=settings.loss, batch_size=settings.batch_size, sampling=settings.sampling,
                         seed=settings.seed, device=settings.device, threads=settings.threads,
                         resident_frames=resident_frames, rate=rate)


def _latent_bits(settings: CompressSettings) -> float | str | None:
    """None for plain grids, else "auto" or the number of bits."""
    b = settings.latent_bits
    if b == "plain":
        return None
    if b == "auto":
        return b
    if isinstance(b, str) or not 0.05 <= b <= 8:
        raise NeuvolError(f"--latent-bits must be auto, plain or a number of bits per value in [0.05, 8], got {b!r}")
    return float(b)


def _rate(bits: float | None, step: float, cfg: NetworkConfig, allowance: int | None, keyframes: int = 1):
    """The rate term's settings: steered to the bits the budget leaves per latent value, or to
    `bits` without a budget; None for plain 8-bit grids."""
    if bits is None or not cfg.latent_features:
        return None
    if allowance is not None:
        rx, ry, rz = cfg.latent_res
        bits = 8 * allowance / (keyframes * cfg.latent_features * rx * ry * rz)
    return RateSettings(step=step, bits_per_value=bits)


def _sizer(settings: CompressSettings, dims, limit: int | None, brick: int, keyframes: int = 1,
           source: str = "") -> Callable:
    """(bits (None: plain), latent features (None: the configured)) -> (network config,
    RateSettings) that fit the size target."""
    def sized(bits: float | None, features: int | None = None):
        cfg = settings.network if features is None else replace(settings.network, latent_features=features)
        if limit is None:
            return cfg, _rate(bits, settings.latent_step, cfg, None, keyframes)
        cfg = fit_latent_res(cfg, dims, limit, brick, keyframes=keyframes, source=source, bits_per_value=bits)
        allowance = limit - fixed_bytes(cfg, dims, brick, keyframes, coded=bits is not None)
        return cfg, _rate(bits, settings.latent_step, cfg, allowance, keyframes)
    return sized


def _scaled(progress: Callable | None, start: float, span: float) -> Callable | None:
    """A trainer's progress as part [start, start + span] of the whole run's."""
    if progress is None or (start, span) == (0.0, 1.0):
        return progress
    t0 = time.perf_counter()

    def report(p):
        frac = start + span * p.fraction
        elapsed = time.perf_counter() - t0
        progress(replace(p, fraction=frac, eta_s=elapsed / max(frac - start, 1e-9) * (1 - frac)))
    return report


def _choose_bits(settings: CompressSettings, sized: Callable, limit: int | None, fit: Callable,
                 on_phase, should_stop):
    """The rate–distortion search's Outcome (core/pipeline/rd_search.py): without one, the fixed bits
    (None: plain grids) and no proxies."""
    bits = _latent_bits(settings)
    if bits != "auto":
        return Outcome(bits)
    if not settings.network.latent_features:
        return Outcome(None)  # no grid: nothing to code or to search
    if limit is None:
        return Outcome(DEFAULT_BITS)
    return search(_train_settings(settings), settings.network.latent_features, sized, fit, on_phase, should_stop,
                  vary_features=settings.search_features)


def _search_record(outcome) -> dict | None:
    if not outcome.proxies:
        return None
    return {"chosen_bits_per_value": outcome.bits, "chosen_features": outcome.features,
            "proxies": [vars(p) for p in outcome.proxies]}


# Header bytes the quality record and the brick section's entry add after the grids are fitted.
SEAL_RESERVE = 256


def _coding_record(asset: Asset, result, rate, room: int | None, search: dict | None = None) -> dict:
    """Fit the grids to the room the budget leaves them (if any) and describe how they were
    trained and stored, for the header and `neuvol info`."""
    stored = {"step": rate.step, "coarsened": 1.0} if room is None else _fit_grids(asset, result.model, rate.step, room)
    values = sum(g.q.size for g in asset.grids)
    coded = sum(len(section_coding.encode(g.q.reshape(g.q.shape[0], -1))) for g in asset.grids)
    record = {"method": "rate", **stored, "target_bits_per_value": round(rate.bits_per_value, 4),
              "bits_per_value": round(8 * coded / max(values, 1), 4), "lambda": result.rate["lambda"]}
    if search is not None:
        record["search"] = search
    return record


def _fit_grids(asset: Asset, model, step: float, max_bytes: int) -> dict:
    """Grids rounded to `step`, coarsened in 1 % steps until the asset's bytes fit max_bytes:
    training steers the coded size to the budget, but only on average, so the last few percent
    are settled here. Returns how the grids were stored, for the header."""
    planes = _planes(model, asset.config)
    scale = 1.0
    while True:
        asset.grids = [LatentGrid.on_steps(p, step * scale) for p in planes]
        size = len(asset.to_bytes())
        if size <= max_bytes or scale > 256:
            return {"step": step * scale, "coarsened": round(scale, 4)}
        scale *= 1.01


def _resident_frames(frames, settings: CompressSettings, source: str, cfg: NetworkConfig,
                     keyframes: int = 1) -> tuple[int, dict]:
    """How many training frames fit the memory limit beside what the process already holds and
    the network's training state (a large budget is a large latent grid)."""
    from ..train.working_set import memory_for  # torch: only a run that trains loads it

    limit = settings.memory_limit or default_limit()
    taken = resident_bytes() + STEP_ALLOWANCE + network_training_bytes(cfg, keyframes)
    slots = frames.count
    while slots > 1 and memory_for(frames, slots) > limit - taken:
        slots -= 1
    need = memory_for(frames, slots)
    if need > limit - taken:
        what = "one frame" if frames.count > 1 else "the volume"
        raise NeuvolError(f"{source}: --memory-limit {mib(limit)} is too small: {what} needs {mib(need)} "
                          f"beside the {mib(taken)} training itself takes")
    return slots, {"limit_bytes": limit, "resident_frames": slots, "training_frames": frames.count}


def _phase(on_phase: Callable | None, name: str, detail: str = "") -> None:
    if on_phase is not None:
        on_phase(Phase(name, detail))


def _evaluation(q: Quality, value_span: float) -> dict:
    if q.samples is None:
        return {"method": "every voxel"}
    return {"method": "subsampled", "samples_per_frame": q.samples, "psnr_db_ci95": q.psnr_ci95_db(value_span)}


def _training_record(result, settings: CompressSettings, group) -> dict:
    """How the asset was trained, for its header."""
    return {"epochs": result.epochs, "seconds": round(result.seconds, 2), "loss": settings.loss, "lr": settings.lr,
            "sampling": settings.sampling, "seed": settings.seed, "stopped": result.stopped,
            "samples_per_second": round(result.samples_per_second), "best_loss": result.best_loss,
            "processes": 1 if group is None else group.size}


def _memory(info: dict) -> dict:
    return {**info, "peak_resident_bytes": peak_resident_bytes()}


def _seal(asset: Asset, quality: dict, source_bytes: int, limit: int | None) -> tuple[Asset, bytes]:
    """Record the measured quality and the final ratio in the header, check the budget, and
    return the asset as it reads back from its bytes (what every caller then saves)."""
    asset.header["quality"] = dict(quality)
    blob = asset.to_bytes()
    asset.header["quality"]["ratio"] = round(source_bytes / len(blob), 3)
    blob = asset.to_bytes()
    if limit is not None and len(blob) > limit:
        raise NeuvolError(f"internal budget error: asset is {len(blob)} bytes, over the {limit} byte target "
                          f"(header reserve {HEADER_RESERVE})")
    return load_asset_bytes(blob), blob


def _snapshots(snapshot, build: Callable) -> Callable | None:
    """The trainer's on_epoch for a SnapshotWriter (core/train/snapshots.py): the model as an asset when
    one is due."""
    if snapshot is None:
        return None

    def on_epoch(model, epoch: int) -> None:
        if snapshot.due():
            snapshot.write(build(model), epoch)

    return on_epoch


def compress(volume: Volume, settings: CompressSettings,
             progress: Callable | None = None, should_stop: Callable[[], bool] | None = None,
             snapshot=None, on_phase: Callable | None = None, group=None) -> CompressResult | None:
    """Compress one volume into an asset that fits the size target. `snapshot`: a
    core/train/snapshots.SnapshotWriter that saves the network as it learns. `progress` sees the
    trainer's Progress per epoch, `on_phase` a trainer.Phase as each step begins. `group`
    (core/train/distributed.Group): one process of a data-parallel run; only rank 0 gets a result."""
    # torch: only a run that trains loads it (the module imports in Blender's Python without it)
    from ..train.trainer import train
    from ..train.working_set import TrainingFrames

    value_range = volume.value_range()
    lo, hi = value_range
    if not hi > lo:
        raise NeuvolError(f"{volume.source or 'volume'}: every voxel is {lo:g}; a constant volume has nothing to compress")
    limit = target_bytes(settings, volume.nbytes)
    brick = choose_brick(volume.dims, limit)
    frames = TrainingFrames(1, volume.dims, lambda _: volume.data, value_range, volume.data.dtype)
    sized = _sizer(settings, volume.dims, limit, brick, source=volume.source)

    def proxy(cfg, ts, start, span):
        return train(frames, cfg, ts, progress=_scaled(progress, start, span), should_stop=should_stop, group=group)
    outcome = _choose_bits(settings, sized, limit, proxy, on_phase, should_stop)
    stopped_in_search = outcome.best is not None and should_stop is not None and should_stop()
    if stopped_in_search:  # keep the best proxy: a whole asset at the budget
        cfg, rate, result = outcome.best
    else:
        cfg, rate = sized(outcome.bits, outcome.features)
    step = rate.step if rate is not None else None
    resident, memory = _resident_frames(frames, settings, volume.source or "volume", cfg)
    if not stopped_in_search:
        ts = _train_settings(settings, resident, rate, outcome.seconds)
        on_epoch = _snapshots(snapshot, lambda model: build_asset(model, cfg, volume, value_range, {}, step=step))
        share = 1.0 - SEARCH_SHARE if outcome.proxies else 1.0
        result = train(frames, cfg, ts, progress=_scaled(progress, 1.0 - share, share), should_stop=should_stop,
                       on_epoch=on_epoch, group=group, on_phase=on_phase)
    search = _search_record(outcome)
    if group is not None and not group.leader:
        return None
    header = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": _source_info(volume),
        "training": _training_record(result, settings, group),
    }
    asset = build_asset(result.model, cfg, volume, value_range, header, step=step)
    if rate is not None:
        room = None if limit is None else limit - brick_grid_bytes(volume.dims, brick) - SEAL_RESERVE
        asset.header["latent_coding"] = _coding_record(asset, result, rate, room, search)
    elif search is not None:  # the search chose plain 8-bit grids
        asset.header["latent_coding"] = {"method": "plain", "search": search}
    _phase(on_phase, "evaluate", "every voxel (the empty-space bricks need the decoded field)")
    q, asset.bricks = volume_quality(asset, volume.data, value_range, brick, NETWORK_BRICK_MARGIN)
    span = hi - lo
    p = psnr_from_mse(q.mse * span ** 2, span)
    err = q.max_abs * span
    asset, blob = _seal(asset, {"psnr_db": round(p, 3), "max_abs_error": err}, volume.nbytes, limit)
    return CompressResult(asset, blob, p, err, volume.nbytes / len(blob), volume.nbytes,
                          result.seconds, result.epochs, result.stopped,
                          evaluation=_evaluation(q, span), memory=_memory(memory))


def keyframe_times(frames: list[int], every: int) -> list[float]:
    """Every `every`-th frame of the list, and the last one, so no frame needs extrapolation."""
    if every < 1:
        raise NeuvolError(f"--keyframe-every must be at least 1, got {every}")
    keys = list(frames[::every])
    if keys[-1] != frames[-1]:
        keys.append(frames[-1])
    return [float(k) for k in keys]


def training_frames(frames: list[int], every: int, keyframes: list[float]) -> list[int]:
    """Indices (into `frames`) of every `every`-th frame plus the keyframes: a keyframe's grid
    is only pinned down where its own frame is seen."""
    if every < 1:
        raise NeuvolError(f"--train-every must be at least 1, got {every}")
    keys = {int(k) for k in keyframes}
    return [i for i, n in enumerate(frames) if i % every == 0 or n in keys]


# Header bytes a sequence adds (frame lists, per-frame PSNR), on top of budget.HEADER_RESERVE.
SEQUENCE_HEADER_RESERVE = 256
SEQUENCE_HEADER_PER_FRAME = 12


def compress_sequence(seq, settings: CompressSettings, progress: Callable | None = None,
                      should_stop: Callable[[], bool] | None = None, snapshot=None,
                      on_phase: Callable | None = None, group=None) -> CompressResult | None:
    """Compress a sequence (core/volume/sequence.py: a VolumeSequence in memory, or a SequenceBox
    whose frames are read on demand) into one asset with a latent grid per keyframe; the size
    target covers all source frames' voxel bytes. With a `group` each process trains on its
    share of the training frames and only rank 0 measures the asset and gets a result."""
    # torch: only a run that trains loads it (the module imports in Blender's Python without it)
    from ..train.trainer import FrameTimes, train
    from ..train.working_set import TrainingFrames

    frames = list(seq.frames)
    if len(frames) < 2:
        raise NeuvolError(f"{seq.source}: a sequence needs at least two frames, got {len(frames)}")
    lo, hi = seq.value_range()
    if not hi > lo:
        raise NeuvolError(f"{seq.source}: every voxel of every frame is {lo:g}; nothing to compress")
    keys = keyframe_times(frames, settings.keyframe_every)
    trained = training_frames(frames, settings.train_every, keys)
    cfg = settings.network
    if cfg.time_encoding == "none":  # direct: +0.4 dB on unseen frames in benchmarks/results/temporal/results.md
        cfg = replace(cfg, time_encoding="direct")
    limit = target_bytes(settings, seq.nbytes)
    if limit is not None:
        reserve = SEQUENCE_HEADER_RESERVE + SEQUENCE_HEADER_PER_FRAME * len(frames)
        # No brick grid for sequences (renderers skip bricks only for single volumes), so the
        # budget is computed with the smallest brick grid added back.
        brick = 64
        room = limit - reserve + brick_grid_bytes(seq.dims, brick)
    else:
        brick, room = 64, None
    sized = _sizer(replace(settings, network=cfg), seq.dims, room, brick, len(keys))
    mine = trained if group is None else group.share(trained)
    times = FrameTimes(tuple(float(frames[i]) for i in mine), tuple(keys))
    data = TrainingFrames(len(mine), seq.dims, lambda j: seq.frame_data(mine[j]), (lo, hi), seq.dtype)
    # auto is plain 8-bit grids for a sequence: on the smoke plume (60 frames, 1:200, 120 s) the
    # rate term at 2 bits measured 36.3 dB pooled against plain's 37.3 (docs/training.md).
    bits = _latent_bits(settings)
    bits = None if bits == "auto" else bits
    try:
        cfg, rate = sized(bits)
    except NeuvolError:
        raise NeuvolError(f"{seq.source}: budget of {limit} bytes is too small for {len(keys)} keyframe grids "
                          f"and this network; lower --ratio, raise --keyframe-every or use a smaller network") from None
    step = rate.step if rate is not None else None
    resident, memory = _resident_frames(data, settings, seq.source, cfg, len(keys))
    ts = _train_settings(settings, resident, rate)
    on_epoch = _snapshots(snapshot, lambda model: build_asset(model, cfg, seq, (lo, hi), {}, keys, step=step))
    result = train(data, cfg, ts, progress=progress, should_stop=should_stop, times=times, on_epoch=on_epoch,
                   group=group, on_phase=on_phase)
    if group is not None and not group.leader:
        return None
    header = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": {"name": Path(seq.source).name, "dtype": np.dtype(seq.dtype).name, "bytes": seq.nbytes,
                   "grid": seq.grid_name, "frames": len(frames), "sha256": seq.sha256()},
        "sequence": {"frames": frames, "trained": [frames[i] for i in trained],
                     "keyframe_every": settings.keyframe_every, "train_every": settings.train_every},
        "training": _training_record(result, settings, group),
    }
    asset = build_asset(result.model, cfg, seq, (lo, hi), header, keys, step=step)
    if rate is not None:
        room = None if limit is None else limit - SEQUENCE_HEADER_RESERVE - SEQUENCE_HEADER_PER_FRAME * len(frames)
        asset.header["latent_coding"] = _coding_record(asset, result, rate, room)
    how = "every voxel" if settings.full_evaluation else "a random subset of voxels"
    _phase(on_phase, "evaluate", f"{len(frames)} frames, {how}")
    q = sequence_quality(asset, frames, seq.frame_data, (lo, hi), settings.full_evaluation, settings.seed)
    span = hi - lo
    trained_set = set(trained)
    per_frame = [{"frame": n, "psnr_db": round(psnr_from_mse(m * span ** 2, span), 3), "trained": i in trained_set}
                 for i, (n, m) in enumerate(zip(frames, q.frame_mse))]
    p = psnr_from_mse(q.mse * span ** 2, span)
    evaluation = _evaluation(q, span)
    quality = {"psnr_db": round(p, 3), "max_abs_error": q.max_abs * span,
               "frame_psnr_db": [round(f["psnr_db"], 2) for f in per_frame]}
    if q.samples is not None:
        quality["evaluation"] = evaluation
    asset, blob = _seal(asset, quality, seq.nbytes, limit)
    return CompressResult(asset, blob, p, q.max_abs * span, seq.nbytes / len(blob), seq.nbytes,
                          result.seconds, result.epochs, result.stopped, per_frame,
                          evaluation=evaluation, memory=_memory(memory))
