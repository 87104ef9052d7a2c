"""Volume in, asset out: budget → train → quantise → measure, as one call.

The PSNR reported is measured by decoding the quantised asset exactly as it is saved (fp16
weights, uint8 grids) at every voxel centre with the numpy evaluator, not on the float model.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from .asset import Asset, LatentGrid, load_asset_bytes
from .bricks import compute_brick_grid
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

    def summary(self) -> dict:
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
                bricks_from: np.ndarray | None = None) -> Asset:
    """Quantise a trained torch model into an Asset (fp16 weights, uint8 grid)."""
    weights = [l.weight.detach().cpu().numpy().astype(np.float16) for l in model.layers]
    biases = [l.bias.detach().cpu().numpy().astype(np.float16) for l in model.layers]
    rx, ry, rz = cfg.latent_res
    lat = model.latent.detach().cpu().numpy()  # (K, texels, F)
    grids = [LatentGrid.quantise(k.T.reshape(cfg.latent_features, rz, ry, rx)) for k in lat]
    asset = Asset(cfg, weights, biases, grids, [0.0], value_range, volume.dims,
                  np.asarray(volume.index_to_world, dtype=np.float64), None, header)
    return asset


def compress(volume: Volume, settings: CompressSettings,
             progress: Callable | None = None, should_stop: Callable[[], bool] | None = None) -> CompressResult:
    """Compress one volume into an asset that fits the size target."""
    from .trainer import TrainSettings, train  # torch is imported only when training

    data, value_range = normalise(volume)
    limit = target_bytes(settings, volume.nbytes)
    cfg = settings.network
    brick = choose_brick(volume.dims, limit)
    if limit is not None:
        cfg = fit_latent_res(cfg, volume.dims, limit, brick, source=volume.source)
    epochs = settings.epochs or (10**9 if settings.time_limit else 200)
    ts = TrainSettings(epochs=epochs, time_limit=settings.time_limit, lr=settings.lr,
                       loss=settings.loss, batch_size=settings.batch_size, sampling=settings.sampling,
                       seed=settings.seed, device=settings.device, threads=settings.threads)
    t0 = time.perf_counter()
    result = train(data, cfg, ts, progress=progress, should_stop=should_stop)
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
    asset.bricks = compute_brick_grid(decoded, brick)
    m = mse(data, decoded) * (value_range[1] - value_range[0]) ** 2
    p = psnr_from_mse(m, value_range[1] - value_range[0])
    err = max_abs_error(data, decoded) * (value_range[1] - value_range[0])
    asset.header["quality"] = {"psnr_db": round(p, 3), "max_abs_error": err}
    blob = asset.to_bytes()
    asset.header["quality"]["ratio"] = round(volume.nbytes / len(blob), 3)
    blob = asset.to_bytes()
    if limit is not None and len(blob) > limit:
        raise NeuvolError(f"internal budget error: asset is {len(blob)} bytes, over the {limit} byte target "
                          f"(header reserve {HEADER_RESERVE})")
    asset = load_asset_bytes(blob)
    return CompressResult(asset, blob, p, err, volume.nbytes / len(blob), volume.nbytes,
                          time.perf_counter() - t0, result.epochs, result.stopped)
