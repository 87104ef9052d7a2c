"""The `.nvol` asset file: one fV-SRN network, its latent grid(s) and everything to place and
decode it (docs/asset-format.md is the byte-level specification).

Loading never executes code (no pickle, no torch.load): a fixed binary prefix, a zlib-compressed
JSON header and little-endian arrays, raw or (format 2) entropy-coded (core/asset/section_coding.py),
each size validated against the file before anything is allocated and each section checked with
CRC-32. Version 1 files (raw sections only) keep loading. Saving is atomic, so a failed save keeps
the previous asset.
"""
from __future__ import annotations

import json
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import NeuvolError
from ..model.config import NetworkConfig
from ..util.atomic import atomic_write_bytes
from . import section_coding
from .bricks import BrickGrid, brick_grid_shape

MAGIC = b"NVOL\x00\r\n\x1a"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
PREFIX = struct.Struct("<8sIII")  # magic, version, header bytes, header crc32
MAX_HEADER_BYTES = 1 << 20
MAX_SECTIONS = 4096
MAX_VOXELS = 1 << 31  # the largest source (and decode) neuvol handles: 2048 x 1024 x 1024
DTYPES = {"float16": np.float16, "float32": np.float32, "uint8": np.uint8}
# What the coded sections of one file may expand to: a small hostile file cannot claim more.
MAX_DECODED_BYTES = 1 << 30
RANS = "rans"


@dataclass
class LatentGrid:
    """One quantised latent grid: q uint8 (F, Rz, Ry, Rx); channel f decodes as lo[f] + q/255·(hi[f] − lo[f])."""

    q: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def dequantised(self) -> np.ndarray:
        """float32 (F, Rz, Ry, Rx)."""
        scale = ((self.hi - self.lo) / 255.0).astype(np.float32)
        return self.q.astype(np.float32) * scale[:, None, None, None] + self.lo[:, None, None, None]

    @classmethod
    def quantise(cls, values: np.ndarray) -> "LatentGrid":
        """Per-channel min/max uint8 quantisation (paper sec. 4.2) of float (F, Rz, Ry, Rx)."""
        v = np.asarray(values, dtype=np.float32)
        if v.size == 0:
            return cls(v.astype(np.uint8), np.zeros(v.shape[0], np.float32), np.zeros(v.shape[0], np.float32))
        lo = v.min(axis=(1, 2, 3))
        hi = v.max(axis=(1, 2, 3))
        hi = np.where(hi > lo, hi, lo + 1e-6).astype(np.float32)
        q = np.rint((v - lo[:, None, None, None]) / (hi - lo)[:, None, None, None] * 255.0)
        return cls(np.clip(q, 0, 255).astype(np.uint8), lo.astype(np.float32), hi)

    @classmethod
    def on_steps(cls, values: np.ndarray, step: float) -> "LatentGrid":
        """Float (F, Rz, Ry, Rx) rounded to multiples of `step`, as quantisation-aware training
        shows them to the network (core/train/latent_rate.py). Channel f's levels are a window of 256
        steps from lo[f] (hi = lo + 255·step, so decoding is the same as for min/max grids);
        a channel spread wider (never seen in training) keeps the 256 around its median."""
        q = np.rint(np.asarray(values, dtype=np.float64) / step)
        if q.size == 0:
            return cls(q.astype(np.uint8), np.zeros(q.shape[0], np.float32), np.zeros(q.shape[0], np.float32))
        qmin, qmax = q.min(axis=(1, 2, 3)), q.max(axis=(1, 2, 3))
        centre = np.rint(np.median(q.reshape(q.shape[0], -1), axis=1)) - 127
        base = np.where(qmax - qmin <= 255, qmin, np.clip(centre, qmin, qmax - 255))
        q8 = np.clip(q - base[:, None, None, None], 0, 255).astype(np.uint8)
        lo = (base * step).astype(np.float32)
        return cls(q8, lo, (lo + np.float32(255 * step)).astype(np.float32))


@dataclass
class Asset:
    """A compressed volume, as stored.

    keyframes: time of each latent grid (one grid at time 0 for a static volume).
    value_range: (min, max) of the source in its own units; the network predicts (v − min)/(max − min).
    header: everything else the file records (source, training statistics, creation time, ...).
    """

    config: NetworkConfig
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    grids: list[LatentGrid]
    keyframes: list[float]
    value_range: tuple[float, float]
    dims: tuple[int, int, int]
    index_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    bricks: BrickGrid | None = None
    header: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION  # of the file it was read from (saving writes the current one)

    def normalised_to_world(self) -> np.ndarray:
        """4x4 from normalised [0, 1]^3 box coordinates to world (voxel centres at (i + .5) / N)."""
        u_to_index = np.eye(4)
        u_to_index[:3, :3] = np.diag(np.array(self.dims, dtype=np.float64))
        u_to_index[:3, 3] = -0.5
        return np.asarray(self.index_to_world, dtype=np.float64) @ u_to_index

    def time_weights(self, time: float | None) -> tuple[int, int, float, float]:
        """(key a, key b, weight of b, normalised time input) for a time in source frame numbers:
        which two keyframe grids a time mixes, as every evaluator (CPU, CUDA, GLSL) reads them."""
        keys = self.keyframes
        if len(keys) == 1 or time is None:
            return 0, 0, 0.0, 0.0
        t = float(np.clip(time, keys[0], keys[-1]))
        b = min(max(int(np.searchsorted(keys, t, side="right")), 1), len(keys) - 1)
        a = b - 1
        wb = (t - keys[a]) / (keys[b] - keys[a])
        tn = (t - keys[0]) / (keys[-1] - keys[0]) if self.config.time_encoding == "direct" else 0.0
        return a, b, float(wb), float(tn)

    def to_bytes(self) -> bytes:
        return _encode(self)


def _sections(asset: Asset) -> list[tuple[str, np.ndarray]]:
    out: list[tuple[str, np.ndarray]] = []
    for i, (w, b) in enumerate(zip(asset.weights, asset.biases)):
        out.append((f"layer{i}.weight", np.asarray(w, dtype=np.float16)))
        out.append((f"layer{i}.bias", np.asarray(b, dtype=np.float16)))
    for k, g in enumerate(asset.grids):
        out.append((f"grid{k}.q", np.asarray(g.q, dtype=np.uint8)))
        out.append((f"grid{k}.lohi", np.stack([g.lo, g.hi], axis=1).astype(np.float32)))
    if asset.bricks is not None:
        out.append(("bricks", np.asarray(asset.bricks.minmax, dtype=np.uint8)))
    return out


def _channels(name: str, shape: tuple[int, ...]) -> int:
    """How many rows a coded uint8 section is coded in: a latent grid's features each have
    their own statistics; a brick grid is one channel."""
    return shape[0] if name.startswith("grid") else 1


def _encode(asset: Asset) -> bytes:
    sections = _sections(asset)
    table, blobs, offset = [], [], 0
    for name, arr in sections:
        raw = np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        entry = {"name": name, "dtype": arr.dtype.name, "shape": list(arr.shape)}
        if arr.dtype == np.uint8 and arr.size and _channels(name, arr.shape) <= section_coding.MAX_CHANNELS:
            coded = section_coding.encode(arr.reshape(_channels(name, arr.shape), -1))
            if len(coded) < len(raw):  # a tiny or noise-like section stays raw
                raw = coded
                entry["coding"] = RANS
        entry.update({"offset": offset, "nbytes": len(raw), "crc32": zlib.crc32(raw)})
        table.append(entry)
        blobs.append(raw)
        offset += len(raw)
    header = dict(asset.header)
    header.update({
        "format": "neuvol",
        "network": asset.config.to_dict(),
        "keyframes": [float(t) for t in asset.keyframes],
        "value_range": [float(asset.value_range[0]), float(asset.value_range[1])],
        "dims": [int(d) for d in asset.dims],
        "index_to_world": [float(x) for x in np.asarray(asset.index_to_world, dtype=np.float64).ravel()],
        "brick_size": asset.bricks.brick if asset.bricks is not None else 0,
        "sections": table,
    })
    packed = zlib.compress(json.dumps(header, separators=(",", ":"), sort_keys=True).encode(), 9)
    return PREFIX.pack(MAGIC, FORMAT_VERSION, len(packed), zlib.crc32(packed)) + packed + b"".join(blobs)


def save_asset(asset: Asset, path: str | os.PathLike) -> int:
    """Write atomically (temp file + rename in the same directory); returns the file size."""
    data = asset.to_bytes()
    atomic_write_bytes(path, data)
    return len(data)


def load_asset(path: str | os.PathLike) -> Asset:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise NeuvolError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise NeuvolError(f"{path}: is a directory, not an asset") from None
    except OSError as e:
        raise NeuvolError(f"{path}: cannot read: {e.strerror or e}") from None
    return load_asset_bytes(data, name=str(path))


def load_asset_bytes(data: bytes, name: str = "<asset>") -> Asset:
    """Parse and validate an asset held in memory (e.g. embedded in a .blend)."""
    def bad(msg: str) -> NeuvolError:  # one line, whatever the file's strings hold
        return NeuvolError(f"{name}: not a valid neuvol asset: {' '.join(msg.split())}")

    if len(data) < PREFIX.size:
        raise bad(f"file is only {len(data)} bytes (truncated?)")
    magic, version, hlen, hcrc = PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise bad("wrong magic bytes (not an .nvol file)")
    if version not in READABLE_VERSIONS:
        raise bad(f"format version {version} is not supported (this neuvol reads versions 1 and 2; "
                  "a newer neuvol wrote it?)")
    if hlen > MAX_HEADER_BYTES or PREFIX.size + hlen > len(data):
        raise bad(f"header size {hlen} exceeds the file ({len(data)} bytes; truncated?)")
    packed = data[PREFIX.size:PREFIX.size + hlen]
    if zlib.crc32(packed) != hcrc:
        raise bad("header checksum mismatch (file altered or damaged)")
    try:
        d = zlib.decompressobj()
        # Real headers expand 1.5-3.5x; capping the expansion keeps a small file from parsing
        # into hundreds of MB of JSON objects (16 MiB of "[],[],..." deflates to 16 KiB).
        text = d.decompress(packed, min(16 * MAX_HEADER_BYTES, 16 * hlen + 65536))
        if d.unconsumed_tail:
            raise bad("header expands beyond the size limit")
        header = json.loads(text)
    except (zlib.error, ValueError, RecursionError) as e:  # ValueError: also JSON, UTF-8, int digit limit
        raise bad(f"header is unreadable ({e})") from None
    if not isinstance(header, dict) or header.get("format") != "neuvol":
        raise bad("header is not a neuvol header")
    try:
        return _decode(header, memoryview(data)[PREFIX.size + hlen:], bad, version)
    except NeuvolError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as e:
        raise bad(f"header field missing or malformed ({type(e).__name__}: {e})") from None


def _decode(header: dict, body: memoryview, bad, version: int) -> Asset:
    table = header["sections"]
    if not isinstance(table, list) or len(table) > MAX_SECTIONS:
        raise bad("section table malformed")
    arrays: dict[str, np.ndarray] = {}
    expected, decoded = 0, 0
    for s in table:
        dtype = DTYPES.get(s["dtype"])
        if dtype is None:
            raise bad(f"section {s['name']!r} has unsupported dtype {s['dtype']!r}")
        shape = tuple(int(n) for n in s["shape"])
        if any(n < 0 for n in shape) or len(shape) > 5:
            raise bad(f"section {s['name']!r} has an invalid shape {shape}")
        nbytes, offset = int(s["nbytes"]), int(s["offset"])
        size = math.prod(shape) * np.dtype(dtype).itemsize  # exact: int64 would wrap (and warn)
        coding = s.get("coding", "raw") if version >= 2 else "raw"
        if coding not in ("raw", RANS) or (coding == RANS and (dtype != np.uint8 or not size)):
            raise bad(f"section {s['name']!r} has an unsupported coding {coding!r}")
        if coding == "raw" and size != nbytes:
            raise bad(f"section {s['name']!r}: size {nbytes} does not match shape {shape}")
        if coding == RANS:
            decoded += size
            if decoded > MAX_DECODED_BYTES:
                raise bad(f"coded sections expand to over {MAX_DECODED_BYTES} bytes")
        if offset != expected or offset + nbytes > len(body):
            raise bad(f"section {s['name']!r} lies outside the file ({len(body)} data bytes; truncated?)")
        raw = body[offset:offset + nbytes]
        if zlib.crc32(raw) != int(s["crc32"]):
            raise bad(f"section {s['name']!r} checksum mismatch (file altered or damaged)")
        if coding == RANS:
            rows = _channels(s["name"], shape)
            try:
                arrays[s["name"]] = section_coding.decode(raw, rows, size // rows).reshape(shape)
            except NeuvolError as e:
                raise bad(f"section {s['name']!r}: {e}") from None
        else:
            arrays[s["name"]] = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype).reshape(shape)
        expected = offset + nbytes
    if expected != len(body):
        raise bad(f"{len(body) - expected} unexpected bytes after the last section")

    try:
        cfg = NetworkConfig.from_dict(header["network"])
    except NeuvolError as e:
        raise bad(str(e)) from None
    if cfg.hidden_layers >= len(table):  # before layer_shapes() builds a list that long
        raise bad(f"{cfg.hidden_layers} hidden layers but only {len(table)} sections")
    weights, biases = [], []
    for i, (o, n) in enumerate(cfg.layer_shapes()):
        w, b = arrays.get(f"layer{i}.weight"), arrays.get(f"layer{i}.bias")
        if w is None or b is None or w.shape != (o, n) or b.shape != (o,):
            raise bad(f"layer {i} weights missing or not of shape ({o}, {n})")
        weights.append(w)
        biases.append(b)
    keyframes = [float(t) for t in header["keyframes"]]
    rx, ry, rz = cfg.latent_res
    grids = []
    for k in range(len(keyframes)):
        q, lohi = arrays.get(f"grid{k}.q"), arrays.get(f"grid{k}.lohi")
        want = (cfg.latent_features, rz, ry, rx)
        if q is None or lohi is None or q.shape != want or lohi.shape != (cfg.latent_features, 2):
            raise bad(f"latent grid {k} missing or not of shape {want}")
        grids.append(LatentGrid(q, lohi[:, 0].copy(), lohi[:, 1].copy()))
    if not keyframes or keyframes != sorted(keyframes) or len(set(keyframes)) != len(keyframes) \
            or not all(math.isfinite(t) for t in keyframes):
        raise bad("keyframe times must be a non-empty increasing list of finite numbers")
    dims = tuple(int(n) for n in header["dims"])
    if len(dims) != 3 or min(dims) < 1 or math.prod(dims) > MAX_VOXELS:
        raise bad(f"invalid dims {dims}")
    bricks = None
    if "bricks" in arrays:
        brick = int(header["brick_size"])
        want = brick_grid_shape(dims, brick) + (2,) if brick >= 1 else None
        if want is None or arrays["bricks"].shape != want:
            raise bad(f"brick grid of shape {arrays['bricks'].shape} does not fit {brick}-voxel bricks of {dims}")
        bricks = BrickGrid(arrays["bricks"], brick)
    m = np.array(header["index_to_world"], dtype=np.float64)
    if m.shape != (16,) or not np.isfinite(m).all():
        raise bad("index_to_world must be 16 finite numbers")
    vr = tuple(float(v) for v in header["value_range"])
    if len(vr) != 2 or not all(np.isfinite(vr)) or vr[1] < vr[0]:
        raise bad(f"invalid value range {vr}")
    extra = {k: v for k, v in header.items() if k not in
             ("network", "keyframes", "value_range", "dims", "index_to_world", "brick_size", "sections")}
    return Asset(cfg, weights, biases, grids, keyframes, vr, dims, m.reshape(4, 4), bricks, extra, version)
