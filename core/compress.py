"""Volume (or sequence) in, asset out: budget → train → quantise → measure, as one call.

The PSNR reported is measured on the quantised asset exactly as it is saved (fp16 weights,
uint8 grids) with the numpy evaluator, not on the float model: at every voxel centre of a
single volume; for a sequence at every source frame, trained or not, pooled over frames (mean
MSE first), on a random subset of voxels unless `full_evaluation` (core/quality.py).
Memory is bounded by `memory_limit`: sources stay in their dtype (a .raw or .npy file mapped,
not read) and a long sequence trains from a rotating working set of frames (core/working_set.py).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from .asset import Asset, LatentGrid, load_asset_bytes
from .bricks import brick_grid_bytes

# How far the network may overshoot its voxel-centre values inside a brick (normalised units);
# with none, skipping changed bonsai pixels by up to 1e-2.
NETWORK_BRICK_MARGIN = 4.0 / 255.0
from .budget import HEADER_RESERVE, choose_brick, fit_latent_res
from .config import NetworkConfig
from .errors import NeuvolError
from .memory import STEP_ALLOWANCE, default_limit, mib, network_training_bytes, peak_resident_bytes, resident_bytes
from .metrics import psnr_from_mse
from .quality import Quality, sequence_quality, volume_quality
from .volume import Volume


@dataclass
class CompressSettings:
    """A size target (ratio or max_bytes; ratio wins if both) plus the network and training setup.

    network: the base network; its latent_res is replaced by the budget's choice when a size
    target is given. epochs: None trains 200 epochs, or until time_limit when one is given.
    Training fields are passed through to trainer.TrainSettings.
    """

    ratio: float | None = None
    max_bytes: int | None = None
    network: NetworkConfig = field(default_factory=NetworkConfig)
    epochs: int | None = None
    time_limit: float | None = None
    lr: float = 0.01
    loss: str = "l1"
    batch_size: int = 16384
    sampling: str = "uniform"
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    keyframe_every: int = 10  # sequences: a latent grid every K-th frame (and at the last frame)
    train_every: int = 1  # sequences: train on every N-th frame (and every keyframe)
    memory_limit: int | None = None  # bytes; None: half the physical RAM (core/memory.py)
    full_evaluation: bool = False  # sequences: every voxel of every frame instead of a subsample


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


def build_asset(model, cfg: NetworkConfig, volume: Volume, value_range, header: dict,
                keyframes: list[float] | None = None) -> Asset:
    """Quantise a trained torch model into an Asset (fp16 weights, one uint8 grid per keyframe,
    each with its own per-channel range). `volume` gives the box: a Volume or a VolumeSequence."""
    weights = [l.weight.detach().cpu().numpy().astype(np.float16) for l in model.layers]
    biases = [l.bias.detach().cpu().numpy().astype(np.float16) for l in model.layers]
    rx, ry, rz = cfg.latent_res
    lat = model.latent.detach().cpu().numpy()  # (K, texels, F)
    grids = [LatentGrid.quantise(k.T.reshape(cfg.latent_features, rz, ry, rx)) for k in lat]
    asset = Asset(cfg, weights, biases, grids, keyframes or [0.0], value_range, volume.dims,
                  np.asarray(volume.index_to_world, dtype=np.float64), None, header)
    return asset


def _train_settings(settings: CompressSettings, resident_frames: int | None = None):
    from .trainer import TrainSettings  # torch is imported only when training

    epochs = settings.epochs or (10**9 if settings.time_limit else 200)
    return TrainSettings(epochs=epochs, time_limit=settings.time_limit, lr=settings.lr,
                         loss=settings.loss, batch_size=settings.batch_size, sampling=settings.sampling,
                         seed=settings.seed, device=settings.device, threads=settings.threads,
                         resident_frames=resident_frames)


def _resident_frames(frames, settings: CompressSettings, source: str, cfg: NetworkConfig,
                     keyframes: int = 1) -> tuple[int, dict]:
    """How many training frames fit the memory limit beside what the process already holds and
    the network's training state (a large budget is a large latent grid)."""
    from .working_set import memory_for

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
    from .trainer import Phase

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
    """The trainer's on_epoch for a SnapshotWriter (core/snapshots.py): the model as an asset when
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
    core/snapshots.SnapshotWriter that saves the network as it learns. `progress` sees the
    trainer's Progress per epoch, `on_phase` a trainer.Phase as each step begins. `group`
    (core/distributed.Group): one process of a data-parallel run; only rank 0 gets a result."""
    from .trainer import train  # torch is imported only when training
    from .working_set import TrainingFrames

    value_range = volume.value_range()
    lo, hi = value_range
    if not hi > lo:
        raise NeuvolError(f"{volume.source or 'volume'}: every voxel is {lo:g}; a constant volume has nothing to compress")
    limit = target_bytes(settings, volume.nbytes)
    cfg = settings.network
    brick = choose_brick(volume.dims, limit)
    if limit is not None:
        cfg = fit_latent_res(cfg, volume.dims, limit, brick, source=volume.source)
    frames = TrainingFrames(1, volume.dims, lambda _: volume.data, value_range, volume.data.dtype)
    resident, memory = _resident_frames(frames, settings, volume.source or "volume", cfg)
    ts = _train_settings(settings, resident)
    on_epoch = _snapshots(snapshot, lambda model: build_asset(model, cfg, volume, value_range, {}))
    result = train(frames, cfg, ts, progress=progress, should_stop=should_stop, on_epoch=on_epoch, group=group,
                   on_phase=on_phase)
    if group is not None and not group.leader:
        return None
    header = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": _source_info(volume),
        "training": _training_record(result, settings, group),
    }
    asset = build_asset(result.model, cfg, volume, value_range, header)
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
    """Compress a sequence (core/sequence_io.py: a VolumeSequence in memory, or a SequenceBox
    whose frames are read on demand) into one asset with a latent grid per keyframe; the size
    target covers all source frames' voxel bytes. With a `group` each process trains on its
    share of the training frames and only rank 0 measures the asset and gets a result."""
    from .trainer import FrameTimes, train
    from .working_set import TrainingFrames

    frames = list(seq.frames)
    if len(frames) < 2:
        raise NeuvolError(f"{seq.source}: a sequence needs at least two frames, got {len(frames)}")
    lo, hi = seq.value_range()
    if not hi > lo:
        raise NeuvolError(f"{seq.source}: every voxel of every frame is {lo:g}; nothing to compress")
    keys = keyframe_times(frames, settings.keyframe_every)
    trained = training_frames(frames, settings.train_every, keys)
    cfg = settings.network
    if cfg.time_encoding == "none":  # direct: +0.4 dB on unseen frames in benchmarks/temporal_results.md
        cfg = replace(cfg, time_encoding="direct")
    limit = target_bytes(settings, seq.nbytes)
    if limit is not None:
        reserve = SEQUENCE_HEADER_RESERVE + SEQUENCE_HEADER_PER_FRAME * len(frames)
        # No brick grid for sequences (renderers skip bricks only for single volumes), so the
        # budget is computed with the smallest brick grid added back.
        brick = 64
        try:
            cfg = fit_latent_res(cfg, seq.dims, limit - reserve + brick_grid_bytes(seq.dims, brick), brick,
                                 keyframes=len(keys))
        except NeuvolError:
            raise NeuvolError(f"{seq.source}: budget of {limit} bytes is too small for {len(keys)} keyframe grids "
                              f"and this network; lower --ratio, raise --keyframe-every or use a smaller network") from None
    mine = trained if group is None else group.share(trained)
    times = FrameTimes(tuple(float(frames[i]) for i in mine), tuple(keys))
    data = TrainingFrames(len(mine), seq.dims, lambda j: seq.frame_data(mine[j]), (lo, hi), seq.dtype)
    resident, memory = _resident_frames(data, settings, seq.source, cfg, len(keys))
    ts = _train_settings(settings, resident)
    on_epoch = _snapshots(snapshot, lambda model: build_asset(model, cfg, seq, (lo, hi), {}, keys))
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
    asset = build_asset(result.model, cfg, seq, (lo, hi), header, keys)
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
