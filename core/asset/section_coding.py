"""Entropy coding of an asset's uint8 sections (latent grids, brick grid) on disk.

A section is coded channel by channel (rows of a (C, N) view) with rANS from `constriction`
(asset format v2, docs/asset-format.md). Each channel's model is its own histogram, stored in the
file as integer frequencies: encoder and decoder build the same model from the same integers,
so decoding never depends on floating-point results that could differ between machines. Only the
stored range [first, last] of a channel's symbols gets frequencies, which is what makes a
quantisation-aware grid (a few dozen levels used per channel) cheap to describe.

Why rANS with static per-channel histograms rather than a generic compressor
(benchmarks/coding.py measures all of them on trained grids): a trained latent grid is close to
memoryless per channel, so its order-0 entropy is the bound a coder can reach. rANS reaches it
within the frequency table's few hundred bytes; lzma's adaptive coder lands a few percent above
it and zstd's Huffman stage well above it on the few-symbol channels of a quantisation-aware grid.

The stream layout (all little-endian):
    u8 channels C, u32 T
    T bytes: zlib of the table, per channel u8 first, u8 last, (last − first + 1) × u16 frequency
    rANS words (u32), channel 0 decoded first
(zlib halves an 8-bit grid's table: its 16 × 256 frequencies were 6 % of the coded grid.)
The decoder validates the table before it allocates anything and checks that the stream is used
up exactly, so a hostile stream fails with NeuvolError; its cost is bounded by the section's
shape, which the caller bounds.
"""
from __future__ import annotations

import struct
import zlib

import constriction
import numpy as np

from ..errors import NeuvolError

MAX_CHANNELS = 255
FREQ_TOTAL = 1 << 16  # the frequencies' scale: u16 per symbol, every used symbol at least 1


def entropy_bits(counts: np.ndarray) -> float:
    """Order-0 entropy in bits of the symbols counted in `counts` (..., symbols), each row its
    own distribution: what `encode` stores for those rows, less its frequency tables."""
    counts = np.asarray(counts, dtype=np.float64)
    p = counts / np.maximum(counts.sum(axis=-1, keepdims=True), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(-np.nansum(counts * np.log2(p)))


def row_counts(rows: np.ndarray) -> np.ndarray:
    """(C, 256) symbol counts of (C, N) uint8 rows, for entropy_bits."""
    return np.stack([np.bincount(r, minlength=256) for r in np.asarray(rows, dtype=np.uint8)])


def _frequencies(counts: np.ndarray) -> np.ndarray:
    """Counts scaled to integers summing to at most FREQ_TOTAL − 1, each used symbol ≥ 1."""
    total = counts.sum()
    f = np.maximum(1, np.floor(counts * ((FREQ_TOTAL - 1 - len(counts)) / total))).astype(np.int64)
    f[counts == 0] = 0
    return f


def _model(freq: np.ndarray):
    # freq / sum in float64 is correctly rounded everywhere, so the decoder's model is the encoder's.
    return constriction.stream.model.Categorical(freq / freq.sum(), perfect=False)


def encode(rows: np.ndarray) -> bytes:
    """Code a (C, N) uint8 array; decode(result, C, N) gives it back bit-exactly."""
    rows = np.asarray(rows, dtype=np.uint8)
    c, n = rows.shape
    if not 1 <= c <= MAX_CHANNELS or n == 0:
        raise ValueError(f"cannot code {c} channels of {n} symbols")
    table, models = [], []
    for row in rows:
        first, last = int(row.min()), int(row.max())
        freq = _frequencies(np.bincount(row - first, minlength=last - first + 1).astype(np.float64))
        table.append(struct.pack("<BB", first, last) + freq.astype("<u2").tobytes())
        models.append((first, freq))
    coder = constriction.stream.stack.AnsCoder()
    for row, (first, freq) in zip(rows[::-1], models[::-1]):  # a stack: the last channel goes in first
        if len(freq) > 1:
            coder.encode_reverse(row.astype(np.int32) - first, _model(freq))
    packed = zlib.compress(b"".join(table), 9)
    return struct.pack("<BI", c, len(packed)) + packed + coder.get_compressed().astype("<u4").tobytes()


def decode(blob: bytes | memoryview, channels: int, n: int) -> np.ndarray:
    """The (channels, n) uint8 array coded in blob; NeuvolError (a message without the file's
    name, which the caller adds) if the stream is not one `encode` could have written."""
    blob = memoryview(blob)
    if len(blob) < 5:
        raise NeuvolError("coded section is too short")
    c, tlen = struct.unpack_from("<BI", blob)
    if c != channels:
        raise NeuvolError(f"coded section does not hold {channels} channels")
    if 5 + tlen > len(blob):
        raise NeuvolError("coded section ends inside its frequency table")
    try:
        d = zlib.decompressobj()
        table = d.decompress(blob[5:5 + tlen], channels * 514)  # the largest table C channels have
        if d.unconsumed_tail or not d.eof:
            raise NeuvolError("coded section's frequency table is too long or incomplete")
    except zlib.error as e:
        raise NeuvolError(f"coded section's frequency table is unreadable ({e})") from None
    table = memoryview(table)
    pos = 0

    def take(size: int) -> memoryview:
        nonlocal pos
        if pos + size > len(table):
            raise NeuvolError("coded section ends inside its frequency table")
        part = table[pos:pos + size]
        pos += size
        return part

    models = []
    for _ in range(channels):
        first, last = struct.unpack("<BB", take(2))
        if last < first:
            raise NeuvolError("coded section has an empty symbol range")
        freq = np.frombuffer(take(2 * (last - first + 1)), "<u2").astype(np.int64)
        if freq[0] == 0 or freq[-1] == 0 or freq.sum() >= FREQ_TOTAL:
            raise NeuvolError("coded section has an invalid frequency table")
        models.append((first, freq))
    if pos != len(table):
        raise NeuvolError("coded section's frequency table has bytes left over")
    rest = blob[5 + tlen:]
    if len(rest) % 4:
        raise NeuvolError("coded section's stream is not whole 32-bit words")
    words = np.frombuffer(rest, "<u4").astype(np.uint32)
    if len(words) and words[-1] == 0:
        raise NeuvolError("coded section's stream is not a sealed rANS stream")
    out = np.empty((channels, n), np.uint8)
    try:
        coder = constriction.stream.stack.AnsCoder(words) if len(words) else constriction.stream.stack.AnsCoder()
        for k, (first, freq) in enumerate(models):
            if len(freq) == 1:
                out[k] = first
                continue
            out[k] = coder.decode(_model(freq), n) + first  # < first + len(freq) ≤ 256
        if not coder.is_empty():
            raise NeuvolError("coded section has data after its last symbol")
    except (ValueError, RuntimeError, OverflowError) as e:
        raise NeuvolError(f"coded section is not a valid rANS stream ({e})") from None
    return out
