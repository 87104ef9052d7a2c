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

# OpenMP threads that spin while waiting collapse when another process holds a core: measured
# here, 2-thread training fell from 280k to 20k samples/s with one core busy; passive waiting
# kept 136k. Must be set before torch or numba load their OpenMP runtime; users can override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .asset import Asset, load_asset, load_asset_bytes, save_asset
from .compress import CompressResult, CompressSettings, compress, compress_sequence
from .config import NetworkConfig
from .errors import NeuvolError
from .evaluator import AssetField, Evaluator, decode
from .volume import Volume
from .sequence_io import VolumeSequence, read_sequence
from .volume_io import read_volume, write_volume

__all__ = [
    "Asset", "AssetField", "CompressResult", "CompressSettings", "Evaluator", "NetworkConfig", "NeuvolError",
    "Volume", "VolumeSequence", "compress", "compress_sequence", "decode", "read_sequence", "load_asset", "load_asset_bytes", "read_volume", "save_asset", "write_volume",
]
