"""Fuzzing the asset reader (issue 17): whatever bytes a damaged or hostile .nvol holds,
`load_asset` returns an asset or raises one `NeuvolError` line naming the file; never another
exception, never a hang, never an allocation out of proportion to the file.

The inputs are real assets (a tiny network trained on a real volume, and a three-keyframe
sequence asset) mutated at three levels, so the fuzzer gets past the checksums instead of
stopping at the first one: the JSON header (any field replaced by any JSON value or raw literal,
or removed, then re-packed with a valid CRC), the sections (lengths, shapes, dtypes, offsets and
contents changed, optionally re-checksummed and re-laid out), and the bytes of the whole file
(flips, insertions, deletions, truncation, overwritten prefix fields). Cases are loaded from
memory (`load_asset_bytes`, which `load_asset` calls after reading the file): measured here, a
load takes 0.03-0.11 ms from memory and 0.26-0.40 ms through a temp file, so the 4,000 cases
take ~10 s; the file path itself is covered by every truncation of both assets below.
"""
from __future__ import annotations

import ast
import json
import resource
import signal
import struct
import tracemalloc
import zlib
from contextlib import contextmanager
from pathlib import Path

import pytest

from neuvol.core.asset.format import PREFIX, load_asset, load_asset_bytes
from neuvol.core.errors import NeuvolError
from support.requirements import require_module

require_module("hypothesis", "pinned in requirements.txt")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

NAME = "fuzzed.nvol"
SENTINEL = "@@raw@@"
# Each case may take this long (one load is ~0.1 ms; a hang is a loop that does not end).
CASE_SECONDS = 5.0


@pytest.fixture(scope="module")
def assets(shared_data) -> list[bytes]:
    """Two real assets, made once: fuel (64x33x32) compressed by a tiny network for 2 epochs
    (weights, grid and brick grid as compress writes them), and a 3-keyframe sequence asset with
    fuel's box (one grid section per keyframe and a `sequence` header)."""
    import torch

    from neuvol.core import CompressSettings, compress
    from neuvol.core.pipeline.compress import build_asset
    from neuvol.core.model.config import NetworkConfig
    from neuvol.core.model.torch_fvsrn import FVSRN
    from neuvol.core.volume.files import read_volume

    vol = read_volume(shared_data / "volumes" / "fuel_64x33x32_uint8.raw")
    net = NetworkConfig(channels=16, hidden_layers=1, latent_features=16, latent_res=(4, 4, 4))
    static = compress(vol, CompressSettings(network=net, epochs=2, batch_size=4096, threads=1, device="cpu"))
    torch.manual_seed(0)
    cfg = NetworkConfig(channels=16, hidden_layers=2, latent_features=16, latent_res=(3, 2, 2), time_encoding="direct")
    keys = [0.0, 10.0, 19.0]
    seq = build_asset(FVSRN(cfg, len(keys)), cfg, vol, (0.0, 255.0),
                      {"sequence": {"frames": list(range(20)), "trained": list(range(0, 20, 2)),
                                    "keyframe_every": 10, "train_every": 2}}, keys)
    blobs = [static.asset_bytes, seq.to_bytes()]
    for b in blobs:
        load_asset_bytes(b)  # both are valid to begin with
    return blobs


def split(blob: bytes) -> tuple[dict, bytes]:
    hlen = struct.unpack_from("<I", blob, 12)[0]
    return json.loads(zlib.decompress(blob[PREFIX.size:PREFIX.size + hlen])), blob[PREFIX.size + hlen:]


def pack(text: bytes, body: bytes) -> bytes:
    packed = zlib.compress(text, 9)
    return struct.pack("<8sIII", b"NVOL\x00\r\n\x1a", 1, len(packed), zlib.crc32(packed)) + packed + body


def paths(node, prefix=()):
    """Every place in the header a value can be replaced: (key, index, ...) tuples, the root too."""
    yield prefix
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield from paths(v, prefix + (k,))


def assign(root, path, value):
    if not path:
        return value
    node = root
    for k in path[:-1]:
        node = node[k]
    if value is DROP:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return root


DROP = object()
INTS = [0, 1, 2, -1, 15, 16, 255, 256, 2**16, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**53 + 1, 2**63 - 1, 2**63,
        2**64, -2**63 - 1, 10**30, -10**30, 10**300]
# What the reader interprets, so these are hit far more often than the sampling of all paths would.
READ = [(k,) for k in ("format", "network", "keyframes", "value_range", "dims", "index_to_world", "brick_size",
                       "sections")] + [("network", k) for k in ("channels", "hidden_layers", "latent_features",
                                                              "latent_res", "activation", "output_mode", "time_encoding")]
# JSON that `json.dumps` cannot produce but a file can hold: the reader's json.loads sees it.
RAW = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1" * 5000, "-0", "1.0", "[" * 3000 + "]" * 3000,
       "{\"a\":" * 2000 + "1" + "}" * 2000, '"\\ud800"', '"float16"', '"uint8"', "[2,2,2,2,2,2]", "[]", "{}"]
json_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.sampled_from(INTS) | st.floats() | st.text(max_size=8)
    | st.sampled_from(["float16", "float32", "uint8", "float64", "object", "neuvol", "density", "direct",
                       "layer0.weight", "grid0.q", "bricks"]),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)
# Header bombs: text that expands far beyond its compressed size, the way a hostile file would.
bomb = st.tuples(st.sampled_from(["0,", "[],", "{},", "\"\","]), st.integers(1, 6_000_000)).map(
    lambda t: "[" + t[0] * t[1] + "0]")


@st.composite
def mutated(draw, blobs):
    """(bytes, what was done): one real asset, changed at up to three levels."""
    blob = draw(st.sampled_from(blobs))
    mode = draw(st.sampled_from(["structure", "structure", "bytes", "both"]))
    log = [mode]
    if mode != "bytes":  # header values and sections, re-packed with a valid header CRC
        header, body = split(blob)
        raw = None
        for _ in range(draw(st.integers(1, 3))):
            kind = draw(st.sampled_from(["value", "field", "drop", "raw", "section", "relayout", "body"]))
            if kind in ("value", "field", "drop", "raw"):
                where = draw(st.sampled_from(READ if kind == "field" else list(paths(header))))
                if kind == "drop" and where:
                    header = assign(header, where, DROP)
                elif kind == "raw" and raw is None:
                    raw = draw(st.sampled_from(RAW) | bomb)
                    header = assign(header, where, SENTINEL)
                else:
                    try:
                        header = assign(header, where, draw(st.sampled_from(INTS) | json_value))
                    except (KeyError, IndexError, TypeError):  # a field under one already replaced
                        pass
                log.append((kind, where))
            elif kind in ("section", "relayout", "body") and isinstance(header, dict) \
                    and isinstance(header.get("sections"), list) and header["sections"] \
                    and all(isinstance(s, dict) for s in header["sections"]):
                table = header["sections"]
                i = draw(st.integers(0, len(table) - 1))
                s = table[i]
                if kind == "section":  # one field of one section entry, anything
                    key = draw(st.sampled_from(["name", "dtype", "shape", "offset", "nbytes", "crc32"]))
                    s[key] = draw(st.sampled_from(INTS) | st.integers(-10, 10**6) | json_value)
                    log.append((kind, i, key, s[key]))
                elif kind == "relayout":  # a section of another length, the body and offsets made consistent
                    try:
                        old = bytes(body[s["offset"]:s["offset"] + s["nbytes"]])
                        n = draw(st.integers(0, 4 * len(old) + 64))
                        new = (old * (n // max(len(old), 1) + 1))[:n] if old else bytes(n)
                        body = body[:s["offset"]] + new + body[s["offset"] + s["nbytes"]:]
                        s["nbytes"] = n
                        if draw(st.booleans()):
                            s["shape"] = draw(st.lists(st.integers(0, 64), max_size=4))
                        s["crc32"] = zlib.crc32(new)
                        for t in table[i + 1:]:
                            t["offset"] += n - len(old)
                        log.append((kind, i, n, s.get("shape")))
                    except (TypeError, KeyError):
                        pass
                else:  # section bytes flipped: NaN/Inf grid ranges and weights, optionally re-checksummed
                    if len(body):
                        body = bytearray(body)
                        for _ in range(draw(st.integers(1, 8))):
                            body[draw(st.integers(0, len(body) - 1))] = draw(st.sampled_from([0, 0x7C, 0x7F, 0xFF]))
                        body = bytes(body)
                    if draw(st.booleans()):
                        for t in table:
                            try:
                                t["crc32"] = zlib.crc32(body[t["offset"]:t["offset"] + t["nbytes"]])
                            except (TypeError, KeyError):
                                pass
                    log.append((kind, i))
        text = json.dumps(header, separators=(",", ":"), sort_keys=True)
        if raw is not None:
            text = text.replace(json.dumps(SENTINEL), raw, 1)
        blob = pack(text.encode(), body)
    for _ in range(0 if mode == "structure" else 1 if mode == "both" else draw(st.integers(1, 3))):  # whole file
        kind = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "u32"]))
        b = bytearray(blob)
        if kind == "flip" and b:
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= draw(st.integers(1, 255))
        elif kind == "insert":
            i = draw(st.integers(0, len(b)))
            b[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "delete" and b:
            i = draw(st.integers(0, len(b) - 1))
            del b[i:i + draw(st.integers(1, 64))]
        elif kind == "truncate":
            del b[draw(st.integers(0, len(b))):]
        elif kind == "u32" and len(b) >= 4:
            i = draw(st.sampled_from([8, 12, 16]) | st.integers(0, len(b) - 4))
            if i + 4 <= len(b):
                v = draw(st.sampled_from([0, 1, len(b), max(len(b) - PREFIX.size, 0), 2**20, 2**20 + 1, 2**31, 2**32 - 1])
                         | st.integers(0, 2**32 - 1))
                struct.pack_into("<I", b, i, v)
        log.append(kind)
        blob = bytes(b)
    return blob, log


class Hang(Exception):
    pass


@contextmanager
def guarded():
    """A hang becomes a failure (SIGALRM after CASE_SECONDS), and the address space is capped
    at 2 GiB over what the process maps now, so a reader that asks for gigabytes fails with
    MemoryError here instead of swapping a shared machine (`check` measures the exact peak)."""
    def alarm(*_):
        raise Hang(f"one load took over {CASE_SECONDS} s")

    old_handler = signal.signal(signal.SIGALRM, alarm)
    old_limit = resource.getrlimit(resource.RLIMIT_AS)
    mapped = int(Path("/proc/self/statm").read_text().split()[0]) * resource.getpagesize()
    resource.setrlimit(resource.RLIMIT_AS, (mapped + (2 << 30), old_limit[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old_limit)
        signal.signal(signal.SIGALRM, old_handler)


def allowed_bytes(n: int) -> int:
    """What loading an n-byte file may allocate: the arrays copied out of it (n), a copy of the
    header (n), and the parsed header: the reader caps its text at 16x the compressed bytes plus
    64 KiB (real headers expand 1.5-3.5x), and parsed JSON costs up to ~30 bytes per character
    (`[],` is a 72-byte list and an 8-byte pointer, plus the text as bytes and as str). Before the
    cap a 16 KiB file could hold 16 MiB of `[],[],...`: some 400 MB of lists."""
    return 2 * n + 30 * (16 * n + 65536) + (1 << 20)


def check(blob: bytes, log) -> None:
    """The property, for one input. tracemalloc sees every Python and numpy allocation, and runs
    only around the load (tracing the fuzzer too would make it 10x slower)."""
    tracemalloc.start()
    signal.setitimer(signal.ITIMER_REAL, CASE_SECONDS)
    try:
        load_asset_bytes(blob, name=NAME)
    except NeuvolError as e:
        msg = str(e)
        assert "\n" not in msg and msg.startswith(f"{NAME}: "), (msg, log)
    except Hang:
        raise
    except Exception as e:  # anything else is a reader bug: name it and what produced it
        raise AssertionError(f"{type(e).__name__}: {str(e)[:300]} after {log}") from e
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak <= allowed_bytes(len(blob)), (peak, len(blob), log)


def fuzz(max_examples: int):
    return settings(max_examples=max_examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck), print_blob=False)


def _run(assets, n):
    @fuzz(n)
    @given(st.data())
    def prop(data):
        check(*data.draw(mutated(assets)))

    with guarded():
        prop()


def test_mutated_assets_load_or_fail_with_one_line(assets):
    """2,000 mutated real assets: the default suite's share (about 15 s on 2 cores); -m slow runs
    40,000."""
    _run(assets, 2_000)


@pytest.mark.slow
def test_mutated_assets_load_or_fail_with_one_line_40k(assets):
    """The same property over 40,000 cases: about 2 minutes on 2 idle cores, 7 on a loaded
    machine. (100,000 took 18 minutes of CI's 90 on a loaded machine, with the whole variant
    compile another 21: CI's full run must fit however busy its machine is.)"""
    _run(assets, 40_000)


def test_every_truncation_through_the_file(assets, tmp_path):
    """load_asset itself on a file cut at every length (and a few bytes appended): a cut file is
    the commonest damage (an interrupted copy), and this covers the path the CLI reads."""
    path = tmp_path / NAME
    with guarded():
        for blob in assets:
            for cut in [*range(len(blob)), len(blob) + 1, len(blob) + 7]:
                data = blob[:cut] if cut <= len(blob) else blob + b"\0" * (cut - len(blob))
                path.write_bytes(data)
                try:
                    load_asset(path)
                    assert cut == len(blob), cut
                except NeuvolError as e:
                    assert "\n" not in str(e) and str(e).startswith(f"{path}: not a valid neuvol asset: "), str(e)


def test_the_reader_never_unpickles():
    """Loading must never run code from the file: no pickle, marshal, eval/exec, np.load (which
    unpickles object arrays unless told not to) or torch.load in the reader or what it imports."""
    import neuvol.core.asset.format as asset_module

    sources = _package_imports(Path(asset_module.__file__))
    banned = {"eval", "exec", "load"}  # load: np.load, torch.load, pickle.load, marshal.load
    for src in sources:
        for node in ast.walk(ast.parse(src.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = {a.name.split(".")[0] for a in node.names} | {(getattr(node, "module", "") or "").split(".")[0]}
                assert not names & {"pickle", "cPickle", "marshal", "shelve", "dill"}, (src.name, names)
            elif isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
                assert name not in banned, f"{src.name}:{node.lineno} calls {name}"
                assert not any(k.arg == "allow_pickle" and not (isinstance(k.value, ast.Constant) and k.value.value is False)
                               for k in node.keywords), f"{src.name}:{node.lineno}"
    assert len(sources) >= 4  # format, atomic, bricks, config, errors, ...: the scan found the imports


def _package_imports(first: Path) -> list[Path]:
    """`first` and every module of the package it imports, directly or not (relative imports)."""
    seen, todo = [], [first]
    while todo:
        src = todo.pop()
        if src in seen:
            continue
        seen.append(src)
        here = src.parent
        for node in ast.walk(ast.parse(src.read_text())):
            if not isinstance(node, ast.ImportFrom) or node.level == 0:
                continue
            base = here.parents[node.level - 2] if node.level > 1 else here
            target = base.joinpath(*(node.module or "").split(".")) if node.module else base
            for name in [None] + [a.name for a in node.names]:
                path = target / name if name else target
                for candidate in (path.with_suffix(".py"), path / "__init__.py"):
                    if candidate.is_file():
                        todo.append(candidate)
    return seen
