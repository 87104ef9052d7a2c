"""The .nvol format: exact round trips, and every kind of damage rejected with a clear message."""
import json
import struct
import zlib

import numpy as np
import pytest

from neuvol.core.asset.format import PREFIX, Asset, LatentGrid, load_asset, load_asset_bytes, save_asset
from neuvol.core.asset.bricks import compute_brick_grid
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError


def make_asset(keyframes=(0.0,), seed=0) -> Asset:
    rng = np.random.default_rng(seed)
    cfg = NetworkConfig(latent_res=(5, 4, 3))
    weights = [rng.standard_normal((o, i)).astype(np.float16) for o, i in cfg.layer_shapes()]
    biases = [rng.standard_normal(o).astype(np.float16) for o, _ in cfg.layer_shapes()]
    grids = [LatentGrid.quantise(rng.standard_normal((16, 3, 4, 5)) * (k + 1)) for k in range(len(keyframes))]
    m = np.eye(4)
    m[:3, :3] = np.diag([0.5, 0.25, 2.0])
    m[:3, 3] = [1.0, -2.0, 3.0]
    bricks = compute_brick_grid(rng.random((9, 10, 11)).astype(np.float32), 4)
    return Asset(cfg, weights, biases, grids, list(keyframes), (-3.5, 120.25), (11, 10, 9), m, bricks,
                 {"source": {"name": "x.raw", "sha256": "ab" * 32}, "training": {"epochs": 3}})


def test_round_trip_is_bit_exact(tmp_path):
    a = make_asset(keyframes=(0.0, 10.0, 20.0))
    path = tmp_path / "a.nvol"
    size = save_asset(a, path)
    assert size == path.stat().st_size
    b = load_asset(path)
    assert b.config == a.config
    for x, y in zip(a.weights + a.biases, b.weights + b.biases):
        assert x.dtype == y.dtype == np.float16 and np.array_equal(x.view(np.uint16), y.view(np.uint16))
    for g, h in zip(a.grids, b.grids):
        assert np.array_equal(g.q, h.q) and np.array_equal(g.lo, h.lo) and np.array_equal(g.hi, h.hi)
    assert b.keyframes == [0.0, 10.0, 20.0]
    assert b.value_range == a.value_range and b.dims == a.dims
    assert np.array_equal(b.index_to_world, a.index_to_world)
    assert np.array_equal(b.bricks.minmax, a.bricks.minmax) and b.bricks.brick == 4
    assert b.header["source"]["sha256"] == "ab" * 32
    assert b.to_bytes() == a.to_bytes()  # saving a loaded asset reproduces the file


def test_each_keyframe_keeps_its_own_quantisation_range():
    a = load_asset_bytes(make_asset(keyframes=(0.0, 1.0)).to_bytes())
    assert not np.allclose(a.grids[0].hi, a.grids[1].hi)
    for g, scale in zip(a.grids, (1, 2)):
        deq = g.dequantised()
        assert deq.max(axis=(1, 2, 3)) == pytest.approx(g.hi, abs=1e-5)


def test_quantisation_error_is_at_most_half_a_step():
    v = np.random.default_rng(1).standard_normal((16, 4, 4, 4)).astype(np.float32) * np.arange(1, 17)[:, None, None, None]
    g = LatentGrid.quantise(v)
    step = (g.hi - g.lo) / 255
    assert np.all(np.abs(g.dequantised() - v) <= step[:, None, None, None] * 0.5 + 1e-6)


@pytest.mark.parametrize("where", ["header", "section", "last byte"])
def test_flipped_byte_is_rejected(where):
    blob = bytearray(make_asset().to_bytes())
    hlen = struct.unpack_from("<I", blob, 12)[0]
    pos = {"header": PREFIX.size + 3, "section": PREFIX.size + hlen + 7, "last byte": len(blob) - 1}[where]
    blob[pos] ^= 0x40
    with pytest.raises(NeuvolError, match="checksum mismatch"):
        load_asset_bytes(bytes(blob), name="damaged.nvol")


@pytest.mark.parametrize("cut", [3, 30, 500, -1])
def test_truncated_file_is_rejected(tmp_path, cut):
    blob = make_asset().to_bytes()
    path = tmp_path / "cut.nvol"
    path.write_bytes(blob[:cut])
    with pytest.raises(NeuvolError, match=r"cut\.nvol: not a valid neuvol asset: .*(truncated|exceeds|outside)"):
        load_asset(path)


def _rewrite_header(blob: bytes, edit) -> bytes:
    magic, version, hlen, _ = PREFIX.unpack_from(blob)
    header = json.loads(zlib.decompress(blob[PREFIX.size:PREFIX.size + hlen]))
    edit(header)
    packed = zlib.compress(json.dumps(header).encode())
    return PREFIX.pack(magic, version, len(packed), zlib.crc32(packed)) + packed + blob[PREFIX.size + hlen:]


def test_absurd_size_field_is_rejected_before_allocating():
    blob = make_asset().to_bytes()

    def huge(h):
        s = h["sections"][0]
        s["shape"] = [2**40, 2**20]
        s["nbytes"] = 2**61
    with pytest.raises(NeuvolError, match="lies outside the file|does not match"):
        load_asset_bytes(_rewrite_header(blob, huge))
    absurd = bytearray(blob)
    struct.pack_into("<I", absurd, 12, 0xFFFFFFF0)
    with pytest.raises(NeuvolError, match="header size"):
        load_asset_bytes(bytes(absurd))


def test_foreign_and_future_files_are_rejected(tmp_path):
    with pytest.raises(NeuvolError, match="wrong magic"):
        load_asset_bytes(b"\x80\x04\x95" + b"\0" * 64, name="model.pt")
    future = bytearray(make_asset().to_bytes())
    struct.pack_into("<I", future, 8, 99)
    with pytest.raises(NeuvolError, match="version 99"):
        load_asset_bytes(bytes(future))
    with pytest.raises(NeuvolError, match="no such file"):
        load_asset(tmp_path / "missing.nvol")


def test_wrong_layer_shape_in_header_is_rejected():
    blob = make_asset().to_bytes()
    with pytest.raises(NeuvolError, match="layer 0 weights"):
        load_asset_bytes(_rewrite_header(blob, lambda h: h["network"].update(channels=48)))
    with pytest.raises(NeuvolError, match="unknown fields"):
        load_asset_bytes(_rewrite_header(blob, lambda h: h["network"].update(evil="__import__('os')")))


def test_failed_save_keeps_the_previous_asset(tmp_path, monkeypatch):
    path = tmp_path / "keep.nvol"
    save_asset(make_asset(seed=0), path)
    before = path.read_bytes()

    def fail(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr("neuvol.core.asset.format.os.replace", fail)
    with pytest.raises(NeuvolError, match="No space left"):
        save_asset(make_asset(seed=1), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.nvol"]  # no temp file left behind
