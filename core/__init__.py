"""bpy-free core of neuvol: volume I/O, model, trainer, asset format, evaluator, renderer, CLI.

The Python API in one place::

    from neuvol.core import read_volume, compress, CompressSettings, save_asset, load_asset, decode, Evaluator
    vol = read_volume("bonsai_256x256x256_uint8.raw")
    result = compress(vol, CompressSettings(ratio=100, time_limit=300))
    save_asset(result.asset, "bonsai.nvol")
    dense = decode(load_asset("bonsai.nvol"), dims=(128, 128, 128))   # source units
    values = Evaluator(result.asset).sample(points)                   # normalised, points in [0,1]^3
    seq = read_sequence("smoke_####_64x96x64.vdb")                    # time-varying: one asset
    plume = compress_sequence(seq, CompressSettings(ratio=200, time_limit=900))
    frame = decode(plume.asset, time=23.5)                            # source frame numbers

Training needs torch; everything else needs numpy (+ numba) only.
"""
import os
from importlib import import_module

# OpenMP threads that spin while waiting collapse when another process holds a core: measured
# here, 2-thread training fell from 280k to 20k samples/s with one core busy; passive waiting
# kept 136k. Must be set before torch or numba load their OpenMP runtime; users can override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# The API is re-exported lazily (PEP 562): importing one submodule (`core.environment`, which
# must work where numba or torch is missing, or `core.volume.files`) does not load the rest.
_EXPORTS = {
    "Asset": "asset.format", "load_asset": "asset.format", "load_asset_bytes": "asset.format",
    "save_asset": "asset.format", "CompressResult": "pipeline.compress", "CompressSettings": "pipeline.settings",
    "compress": "pipeline.compress", "compress_sequence": "pipeline.compress", "NetworkConfig": "model.config",
    "NeuvolError": "errors", "AssetField": "evaluation.evaluator", "Evaluator": "evaluation.evaluator",
    "decode": "evaluation.evaluator", "Volume": "volume.volume", "VolumeSequence": "volume.sequence",
    "read_sequence": "volume.sequence", "read_volume": "volume.files", "write_volume": "volume.files",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
