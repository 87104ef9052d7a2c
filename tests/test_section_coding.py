"""Asset format v2's entropy-coded sections: bit-exact round trips of every shape of statistics
a grid can have, the coded size near the entropy, and hostile streams refused in one line."""
import json
import struct
import tracemalloc
import zlib

import numpy as np
import pytest

from neuvol.core.asset import section_coding as sc
from neuvol.core.asset.format import PREFIX, Asset, LatentGrid, load_asset_bytes
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError


def laplace_rows(channels=16, n=20000, scale=1.5, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(rng.laplace(100, scale, (channels, n))), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("case", ["laplace", "uniform 8-bit", "constant channel", "one symbol", "two levels",
                                  "extremes 0 and 255", "one channel", "one value"])
def test_round_trip_is_bit_exact(case):
    rng = np.random.default_rng(3)
    rows = {
        "laplace": laplace_rows(),
        "uniform 8-bit": rng.integers(0, 256, (4, 5000), dtype=np.uint8),
        "constant channel": np.concatenate([laplace_rows(2, 3000), np.full((1, 3000), 77, np.uint8)]),
        "one symbol": np.zeros((3, 1000), np.uint8),
        "two levels": (rng.random((5, 999)) < 0.01).astype(np.uint8) * 9,
        "extremes 0 and 255": rng.choice(np.array([0, 255], np.uint8), (2, 4096)),
        "one channel": laplace_rows(1, 50000, 0.3),
        "one value": np.array([[200]], np.uint8),
    }[case]
    blob = sc.encode(rows)
    assert np.array_equal(sc.decode(blob, *rows.shape), rows)


def test_coded_size_is_close_to_the_order0_entropy():
    """What rANS is chosen for (benchmarks/coding.py): within 1 % plus the tables of the bound."""
    rows = laplace_rows(16, 40000, 1.2)
    blob = sc.encode(rows)
    bound = sc.entropy_bits(sc.row_counts(rows)) / 8
    assert bound < len(blob) <= 1.01 * bound + 16 * 40


def hostile_streams():
    rows = laplace_rows(4, 5000)
    good = sc.encode(rows)
    c, tlen = struct.unpack_from("<BI", good)
    table = zlib.decompress(good[5:5 + tlen])

    def with_table(t: bytes) -> bytes:
        packed = zlib.compress(t)
        return struct.pack("<BI", c, len(packed)) + packed + good[5 + tlen:]
    first, last = table[0], table[1]
    zero_freq = bytearray(table)
    zero_freq[2:4] = b"\0\0"
    big_freq = bytearray(table)
    big_freq[2:4] = b"\xff\xff"
    return {
        "truncated stream": good[:-8],
        "truncated table": good[:5 + tlen // 2],
        "extra words": good + struct.pack("<I", 12345),
        "odd length": good + b"\1",
        "unsealed": good[:-4] + b"\0\0\0\0",
        "wrong channel count": struct.pack("<B", 3) + good[1:],
        "table length beyond the stream": good[:1] + struct.pack("<I", 1 << 30) + good[5:],
        "table not zlib": good[:5] + b"\x00" * tlen + good[5 + tlen:],
        "empty range": with_table(bytes([last, first]) + table[2:]),
        "table too long": with_table(table + b"\x05\x05\x01\x00"),
        "table bomb": with_table(table + b"\0" * 10_000_000),
        "zero frequency at an end": with_table(bytes(zero_freq)),
        "frequencies over the scale": with_table(bytes(big_freq)),
        "garbage": bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8)),
    }


@pytest.mark.parametrize("case", sorted(hostile_streams()))
def test_hostile_stream_is_a_one_line_error(case):
    """Refused with one line, and before doing work the stream cannot justify: the table bomb's
    10 MB of zeros are never inflated (memory, not seconds, so a busy machine cannot fail it)."""
    blob = hostile_streams()[case]
    tracemalloc.start()
    try:
        with pytest.raises(NeuvolError) as e:
            sc.decode(blob, 4, 5000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in str(e.value)
    assert peak < 4 * len(blob) + (1 << 20), peak


def coded_asset() -> Asset:
    """A small asset whose grids are stored on steps, as quantisation-aware training leaves them."""
    rng = np.random.default_rng(5)
    cfg = NetworkConfig(latent_res=(12, 10, 8))
    weights = [rng.standard_normal((o, i)).astype(np.float16) for o, i in cfg.layer_shapes()]
    biases = [rng.standard_normal(o).astype(np.float16) for o, _ in cfg.layer_shapes()]
    grids = [LatentGrid.on_steps(rng.laplace(0, 0.2, (16, 8, 10, 12)), 0.125) for _ in range(2)]
    return Asset(cfg, weights, biases, grids, [0.0, 4.0], (0.0, 1.0), (24, 20, 16), np.eye(4), None, {})


def test_asset_with_coded_grids_round_trips_and_is_smaller():
    a = coded_asset()
    blob = a.to_bytes()
    header = json.loads(zlib.decompress(blob[PREFIX.size:PREFIX.size + PREFIX.unpack_from(blob)[2]]))
    grids = [s for s in header["sections"] if s["name"].endswith(".q")]
    assert PREFIX.unpack_from(blob)[1] == 2
    assert all(s["coding"] == "rans" and s["nbytes"] < 0.5 * 16 * 960 for s in grids)
    b = load_asset_bytes(blob)
    for g, h in zip(a.grids, b.grids):
        assert np.array_equal(g.q, h.q) and np.array_equal(g.lo, h.lo) and np.array_equal(g.hi, h.hi)
    assert b.to_bytes() == blob


def test_grid_on_steps_decodes_to_multiples_of_the_step():
    v = np.random.default_rng(2).laplace(0, 0.3, (16, 6, 7, 8))
    g = LatentGrid.on_steps(v, 0.125)
    d = g.dequantised().astype(np.float64)
    assert np.array_equal(d, np.rint(v / 0.125) * 0.125)  # exact: the step is a power of two


def _recrc(blob: bytes, section: str, edit) -> bytes:
    """Replace a section's bytes by edit(bytes) with a matching CRC and size: damage a checksum
    cannot see."""
    magic, version, hlen, _ = PREFIX.unpack_from(blob)
    header = json.loads(zlib.decompress(blob[PREFIX.size:PREFIX.size + hlen]))
    body = blob[PREFIX.size + hlen:]
    parts, offset = [], 0
    for s in header["sections"]:
        raw = body[s["offset"]:s["offset"] + s["nbytes"]]
        if s["name"] == section:
            raw = edit(raw)
        s.update(offset=offset, nbytes=len(raw), crc32=zlib.crc32(raw))
        parts.append(raw)
        offset += len(raw)
    packed = zlib.compress(json.dumps(header).encode())
    return PREFIX.pack(magic, version, len(packed), zlib.crc32(packed)) + packed + b"".join(parts)


@pytest.mark.parametrize("edit", ["truncated", "extended", "garbage"])
def test_hostile_coded_section_with_a_valid_checksum_names_the_file_and_section(edit):
    blob = coded_asset().to_bytes()
    change = {"truncated": lambda r: r[:-4], "extended": lambda r: r + b"\1\0\0\0",
              "garbage": lambda r: r[:5] + bytes(len(r) - 5)}[edit]
    with pytest.raises(NeuvolError, match=r"^hostile\.nvol: not a valid neuvol asset: section 'grid1\.q': coded"):
        load_asset_bytes(_recrc(blob, "grid1.q", change), name="hostile.nvol")


def test_a_coded_section_cannot_claim_more_than_the_decode_limit():
    blob = coded_asset().to_bytes()
    magic, version, hlen, _ = PREFIX.unpack_from(blob)
    header = json.loads(zlib.decompress(blob[PREFIX.size:PREFIX.size + hlen]))
    header["sections"][next(i for i, s in enumerate(header["sections"]) if s["name"] == "grid0.q")]["shape"] = [16, 2**14, 2**14, 2**10]
    packed = zlib.compress(json.dumps(header).encode())
    forged = PREFIX.pack(magic, version, len(packed), zlib.crc32(packed)) + packed + blob[PREFIX.size + hlen:]
    with pytest.raises(NeuvolError, match="expand to over"):
        load_asset_bytes(forged)


def test_v1_files_never_have_coded_sections():
    """A version 1 file's reader ignores `coding`: a v1 header naming one reads the section raw,
    so it fails on its size, never decodes."""
    blob = coded_asset().to_bytes()
    v1 = bytearray(blob)
    struct.pack_into("<I", v1, 8, 1)
    with pytest.raises(NeuvolError, match="does not match shape"):
        load_asset_bytes(bytes(v1))


@pytest.mark.parametrize("n", [4000, 6000])
def test_a_stream_read_as_another_shape_is_refused(n):
    """A header whose shape is not the one coded reads past (or short of) the stream's end."""
    rows = laplace_rows(4, 5000)
    with pytest.raises(NeuvolError, match="data after its last symbol|not a valid rANS stream"):
        sc.decode(sc.encode(rows), 4, n)
