"""Volume (or sequence) in, asset out: budget → train → quantise → measure, as one call.

The PSNR reported is measured by decoding the quantised asset exactly as it is saved (fp16
weights, uint8 grids) at every voxel centre with the numpy evaluator, not on the float model;
for a sequence at every source frame, trained or not, pooled over frames (mean MSE first).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from .asset import Asset, LatentGrid, load_asset_bytes
from .bricks import brick_grid_bytes, compute_brick_grid

# How far the network may overshoot its voxel-centre values inside a brick (normalised units);
# with none, skipping changed bonsai pixels by up to 1e-2.
NETWORK_BRICK_MARGIN = 4.0 / 255.0
from .budget import HEADER_RESERVE, choose_brick, fit_latent_res
from .config import NetworkConfig
from .errors import NeuvolError
from .evaluator import decode_normalised
from .metrics import max_abs_error, mse, psnr_from_mse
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


def normalise(volume: Volume) -> tuple[np.ndarray, tuple[float, float]]:
    """(Z, Y, X) float32 in [0, 1] and the (min, max) it was scaled from."""
    lo, hi = volume.value_range()
    if not hi > lo:
        raise NeuvolError(f"{volume.source or 'volume'}: every voxel is {lo:g}; a constant volume has nothing to compress")
    data = (volume.data.astype(np.float32) - np.float32(lo)) / np.float32(hi - lo)
    return data, (lo, hi)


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


def _train_settings(settings: CompressSettings):
    from .trainer import TrainSettings  # torch is imported only when training

    epochs = settings.epochs or (10**9 if settings.time_limit else 200)
    return TrainSettings(epochs=epochs, time_limit=settings.time_limit, lr=settings.lr,
                         loss=settings.loss, batch_size=settings.batch_size, sampling=settings.sampling,
                         seed=settings.seed, device=settings.device, threads=settings.threads)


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
             snapshot=None) -> CompressResult:
    """Compress one volume into an asset that fits the size target. `snapshot`: a
    core/snapshots.SnapshotWriter that saves the network as it learns."""
    from .trainer import train  # torch is imported only when training

    data, value_range = normalise(volume)
    limit = target_bytes(settings, volume.nbytes)
    cfg = settings.network
    brick = choose_brick(volume.dims, limit)
    if limit is not None:
        cfg = fit_latent_res(cfg, volume.dims, limit, brick, source=volume.source)
    ts = _train_settings(settings)
    on_epoch = _snapshots(snapshot, lambda model: build_asset(model, cfg, volume, value_range, {}))
    result = train(data, cfg, ts, progress=progress, should_stop=should_stop, on_epoch=on_epoch)
    header = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": _source_info(volume),
        "training": {"epochs": result.epochs, "seconds": round(result.seconds, 2), "loss": settings.loss,
                     "lr": settings.lr, "sampling": settings.sampling, "seed": settings.seed,
                     "stopped": result.stopped, "samples_per_second": round(result.samples_per_second),
                     "best_loss": result.best_loss},
    }
    asset = build_asset(result.model, cfg, volume, value_range, header)
    decoded = decode_normalised(asset)
    asset.bricks = compute_brick_grid(decoded, brick, margin=NETWORK_BRICK_MARGIN)
    m = mse(data, decoded) * (value_range[1] - value_range[0]) ** 2
    p = psnr_from_mse(m, value_range[1] - value_range[0])
    err = max_abs_error(data, decoded) * (value_range[1] - value_range[0])
    asset, blob = _seal(asset, {"psnr_db": round(p, 3), "max_abs_error": err}, volume.nbytes, limit)
    return CompressResult(asset, blob, p, err, volume.nbytes / len(blob), volume.nbytes,
                          result.seconds, result.epochs, result.stopped)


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
                      should_stop: Callable[[], bool] | None = None, snapshot=None) -> CompressResult:
    """Compress a VolumeSequence (core/sequence_io.py) into one asset with a latent grid per
    keyframe; the size target covers all source frames' voxel bytes."""
    from .trainer import FrameTimes, train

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
    scale = np.float32(hi - lo)
    stack = (seq.data[trained].astype(np.float32) - np.float32(lo)) / scale
    ts = _train_settings(settings)
    times = FrameTimes(tuple(float(frames[i]) for i in trained), tuple(keys))
    on_epoch = _snapshots(snapshot, lambda model: build_asset(model, cfg, seq, (lo, hi), {}, keys))
    result = train(stack, cfg, ts, progress=progress, should_stop=should_stop, times=times, on_epoch=on_epoch)
    del stack
    header = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": {"name": Path(seq.source).name, "dtype": seq.data.dtype.name, "bytes": seq.nbytes,
                   "grid": seq.grid_name, "frames": len(frames), "sha256": seq.sha256()},
        "sequence": {"frames": frames, "trained": [frames[i] for i in trained],
                     "keyframe_every": settings.keyframe_every, "train_every": settings.train_every},
        "training": {"epochs": result.epochs, "seconds": round(result.seconds, 2), "loss": settings.loss,
                     "lr": settings.lr, "sampling": settings.sampling, "seed": settings.seed,
                     "stopped": result.stopped, "samples_per_second": round(result.samples_per_second),
                     "best_loss": result.best_loss},
    }
    asset = build_asset(result.model, cfg, seq, (lo, hi), header, keys)
    per_frame, total, err = [], 0.0, 0.0
    trained_set = set(trained)
    for i, n in enumerate(frames):
        ref = (seq.data[i].astype(np.float32) - np.float32(lo)) / scale
        decoded = decode_normalised(asset, time=float(n))
        m = mse(ref, decoded)
        total += m
        err = max(err, max_abs_error(ref, decoded))
        per_frame.append({"frame": n, "psnr_db": round(psnr_from_mse(m * (hi - lo) ** 2, hi - lo), 3),
                          "trained": i in trained_set})
    p = psnr_from_mse(total / len(frames) * (hi - lo) ** 2, hi - lo)
    quality = {"psnr_db": round(p, 3), "max_abs_error": err * (hi - lo),
               "frame_psnr_db": [round(f["psnr_db"], 2) for f in per_frame]}
    asset, blob = _seal(asset, quality, seq.nbytes, limit)
    return CompressResult(asset, blob, p, err * (hi - lo), seq.nbytes / len(blob), seq.nbytes,
                          result.seconds, result.epochs, result.stopped, per_frame)
