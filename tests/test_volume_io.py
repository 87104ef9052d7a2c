"""Volume import/export against the real shared data and the real OpenVDB library."""
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.errors import NeuvolError
from neuvol.core.volume.volume import Volume
from neuvol.core.volume import files
from neuvol.core.volume.files import import_openvdb, parse_raw_name, read_volume, write_volume
from support.requirements import require


@pytest.fixture(scope="module")
def vdb():
    try:
        return import_openvdb()
    except NeuvolError as exc:
        require(False, str(exc))


@pytest.fixture
def volumes(shared_data) -> Path:
    return shared_data / "volumes"


@pytest.fixture
def smoke(shared_data) -> Path:
    return shared_data / "sequences" / "smoke_plume"


def raises_naming(path, match: str):
    """A NeuvolError whose one-line message names the file and matches `match`."""
    class Check:
        def __enter__(self):
            self.ctx = pytest.raises(NeuvolError, match=match)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.ctx.__exit__(*exc)
            if handled:
                message = str(self.info.value)
                assert str(path) in message and "\n" not in message, message
            return handled

    return Check()


# -------------------------------------------------------------------------------- names


@pytest.mark.parametrize("name, expected", [
    ("bonsai_256x256x256_uint8.raw", ((256, 256, 256), np.uint8)),
    ("mni152_2009_193x229x193_int16.raw", ((193, 229, 193), np.int16)),
    ("smoke_0009_64x96x64_float32.raw", ((64, 96, 64), np.float32)),
    ("/some/dir/engine_256x256x128_UINT16.raw", ((256, 256, 128), np.uint16)),
    ("x_2x3x4_float64.raw", ((2, 3, 4), np.float64)),
    ("bonsai.raw", None),
    ("bonsai_256x256x256.raw", None),
    ("bonsai_256x256x256_int32.raw", None),
    ("bonsai_256x256_uint8.raw", None),
])
def test_parse_raw_name(name, expected):
    parsed = parse_raw_name(name)
    if expected is None:
        assert parsed is None
    else:
        assert parsed == (expected[0], np.dtype(expected[1]))


def test_shared_volumes_all_parse(volumes):
    for path in sorted(volumes.glob("*.raw")):
        dims, dtype = parse_raw_name(path)
        assert np.prod(dims) * dtype.itemsize == path.stat().st_size, path.name


# ---------------------------------------------------------------------------------- raw


def test_read_real_raw_layout(volumes):
    path = volumes / "mni152_2009_193x229x193_int16.raw"
    volume = read_volume(path)
    assert volume.dims == (193, 229, 193)
    assert volume.data.shape == (193, 229, 193) and volume.data.dtype == np.int16
    flat = np.fromfile(path, dtype="<i2")
    # x fastest: voxel (x, y, z) = (5, 7, 11) lives at z * X * Y + y * X + x
    assert volume.data[11, 7, 5] == flat[11 * 193 * 229 + 7 * 193 + 5]
    assert volume.source == str(path) and volume.grid_name == "mni152_2009"
    np.testing.assert_array_equal(volume.index_to_world, np.eye(4))


def test_read_raw_float_and_voxel_size(volumes):
    volume = read_volume(volumes / "carotid_76x49x45_float32.raw", voxel_size=(0.5, 1.0, 2.0))
    assert volume.data.dtype == np.float32 and volume.dims == (76, 49, 45)
    np.testing.assert_allclose(volume.voxel_size, (0.5, 1.0, 2.0))
    np.testing.assert_allclose(read_volume(volumes / "fuel_64x33x32_uint8.raw", voxel_size=0.25).voxel_size,
                               (0.25, 0.25, 0.25))


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "int16", "float32", "float64"])
def test_raw_round_trip_every_dtype(tmp_path, volumes, dtype):
    source = read_volume(volumes / "headsq_64x64x93_int16.raw").data
    data = source.astype(dtype)
    path = tmp_path / f"headsq_64x64x93_{dtype}.raw"
    write_volume(path, data)
    assert path.stat().st_size == data.nbytes
    back = read_volume(path)
    assert back.data.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_array_equal(np.fromfile(path, dtype=np.dtype(dtype).newbyteorder("<")), data.ravel())


def test_raw_explicit_shape_dtype_and_big_endian(tmp_path, volumes):
    data = read_volume(volumes / "fuel_64x33x32_uint8.raw").data.astype(np.uint16) * 200
    path = tmp_path / "fuel_big.raw"
    path.write_bytes(data.astype(">u2").tobytes())
    back = read_volume(path, shape=(64, 33, 32), dtype="uint16", byteorder="big")
    assert back.data.dtype == np.uint16 and back.data.dtype.isnative
    np.testing.assert_array_equal(back.data, data)
    # little-endian reading of the same bytes gives the byte-swapped values
    little = read_volume(path, shape=(64, 33, 32), dtype=np.uint16)
    np.testing.assert_array_equal(little.data, data.byteswap())
    # an explicit shape/dtype overrides the name
    named = tmp_path / "flat_4096x1x1_uint8.raw"
    named.write_bytes(bytes(range(256)) * 16)
    assert read_volume(named, shape=(16, 16, 16)).data.shape == (16, 16, 16)
    assert read_volume(named, shape=(2048, 1, 1), dtype="int16").data.dtype == np.int16


def test_npy_round_trip(tmp_path, volumes):
    data = read_volume(volumes / "hydrogen_64x64x64_float32.raw").data
    path = tmp_path / "hydrogen.npy"
    write_volume(path, Volume(data, np.diag([2.0, 2.0, 2.0, 1.0])))
    back = read_volume(path, voxel_size=2.0)
    assert back.data.dtype == np.float32
    np.testing.assert_array_equal(back.data, data)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind
    big = tmp_path / "big_endian.npy"
    np.save(big, data.astype(">f8"))
    back = read_volume(big)
    assert back.data.dtype == np.float64 and back.data.dtype.isnative
    np.testing.assert_array_equal(back.data, data)


# ---------------------------------------------------------------------------------- vdb


def test_vdb_round_trip_with_transform(tmp_path, vdb, volumes):
    data = read_volume(volumes / "carotid_76x49x45_float32.raw").data + 1.0  # no zeros: all active
    i2w = np.array([[0.0, -0.02, 0.0, 1.5],
                    [0.03, 0.0, 0.0, -2.0],
                    [0.0, 0.0, 0.05, 0.25],
                    [0.0, 0.0, 0.0, 1.0]])
    path = tmp_path / "carotid.vdb"
    write_volume(path, Volume(data, i2w), grid_name="flow")
    back = read_volume(path)  # the only float grid, though not named density
    assert back.grid_name == "flow" and back.data.dtype == np.float32
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_allclose(back.index_to_world, i2w, atol=1e-12)
    header = vdb.readAllGridMetadata(str(path))[0]
    assert header.gridClass == vdb.GridClass.FOG_VOLUME and isinstance(header, vdb.FloatGrid)
    # OpenVDB's own view of voxel (x, y, z) = (3, 4, 5): value and world position
    grid = vdb.read(str(path), "flow")
    assert grid.getConstAccessor().getValue((3, 4, 5)) == data[5, 4, 3]
    np.testing.assert_allclose(grid.transform.indexToWorld((3, 4, 5)), (i2w @ [3, 4, 5, 1])[:3])


def test_vdb_double_and_integer_sources(tmp_path, vdb, volumes):
    source = read_volume(volumes / "fuel_64x33x32_uint8.raw").data
    double = source.astype(np.float64) / 7.0 + 1.0
    write_volume(tmp_path / "d.vdb", double)
    back = read_volume(tmp_path / "d.vdb")
    assert back.data.dtype == np.float64
    np.testing.assert_array_equal(back.data, double)
    assert isinstance(vdb.readAllGridMetadata(str(tmp_path / "d.vdb"))[0], vdb.DoubleGrid)
    write_volume(tmp_path / "u8.vdb", source + 1)
    back = read_volume(tmp_path / "u8.vdb")
    assert back.data.dtype == np.float32
    np.testing.assert_array_equal(back.data, (source + 1).astype(np.float32))


def test_vdb_zero_border_becomes_active_bbox_with_shifted_transform(tmp_path, vdb):
    data = np.zeros((10, 12, 14), np.float32)  # (Z, Y, X)
    data[2:7, 3:9, 4:11] = np.arange(5 * 6 * 7, dtype=np.float32).reshape(5, 6, 7) + 1
    i2w = np.diag([0.5, 0.25, 2.0, 1.0])
    i2w[:3, 3] = (10.0, 20.0, 30.0)
    path = tmp_path / "shifted.vdb"
    write_volume(path, data, index_to_world=i2w)
    back = read_volume(path)
    np.testing.assert_array_equal(back.data, data[2:7, 3:9, 4:11])
    # our (0, 0, 0) is source voxel (x, y, z) = (4, 3, 2)
    np.testing.assert_allclose(back.index_to_world @ [0, 0, 0, 1], i2w @ [4, 3, 2, 1])
    np.testing.assert_allclose(back.index_to_world @ [6, 5, 4, 1], i2w @ [10, 8, 6, 1])


def test_sparse_smoke_vdb_matches_raw_frame(vdb, smoke):
    path = smoke / "vdb" / "smoke_0029_64x96x64.vdb"
    volume = read_volume(path)
    raw = read_volume(smoke / "raw" / "smoke_0029_64x96x64_float32.raw").data
    expected = np.where(raw <= 1e-4, 0.0, raw).astype(np.float32)
    grid = vdb.read(str(path), "density")
    lo, hi = grid.evalActiveVoxelBoundingBox()
    assert volume.dims == tuple(h - l + 1 for l, h in zip(lo, hi)) and volume.dims != (64, 96, 64)
    assert volume.data.dtype == np.float32 and volume.grid_name == "density"
    inside = expected[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    np.testing.assert_array_equal(volume.data, inside)
    assert np.count_nonzero(volume.data) == grid.activeVoxelCount()
    # voxel centres: ours (i, j, k) is OpenVDB's lo + (i, j, k); the README's box is
    # [0, 1] x [0, 1.5] x [0, 1] with 1/64 voxels, centres at (index + 0.5) / 64
    for ours in [(0, 0, 0), (3, 7, 11), tuple(d - 1 for d in volume.dims)]:
        theirs = tuple(int(a + b) for a, b in zip(lo, ours))
        world = (volume.index_to_world @ [*ours, 1])[:3]
        np.testing.assert_allclose(world, grid.transform.indexToWorld(theirs), atol=1e-12)
        np.testing.assert_allclose(world, (np.array(theirs) + 0.5) / 64, atol=1e-12)
    np.testing.assert_allclose(volume.voxel_size, 1 / 64)


def test_vdb_inactive_values_read_as_background(tmp_path, vdb):
    grid = vdb.FloatGrid(0.0)
    grid.name = "density"
    acc = grid.getAccessor()
    acc.setValueOn((0, 0, 0), 2.0)
    acc.setValueOff((1, 0, 0), 9.0)  # inactive but not background: must not leak into the box
    acc.setValueOn((2, 0, 0), 3.0)
    vdb.write(str(tmp_path / "inactive.vdb"), grids=[grid])
    back = read_volume(tmp_path / "inactive.vdb")
    np.testing.assert_array_equal(back.data, [[[2.0, 0.0, 3.0]]])


def test_vdb_grid_choice(tmp_path, vdb):
    def grid(kind, name, value):
        g = kind()
        g.name = name
        g.getAccessor().setValueOn((1, 2, 3), value)
        return g

    both = tmp_path / "both.vdb"
    grids = [grid(vdb.FloatGrid, "temperature", 5.0), grid(vdb.FloatGrid, "density", 7.0),
             grid(vdb.Int32Grid, "flags", 1)]
    vdb.write(str(both), grids=grids, metadata={"creator": "neuvol test"})  # file metadata too
    assert read_volume(both).data.item() == 7.0
    assert read_volume(both, grid="temperature").data.item() == 5.0
    with raises_naming(both, r"no grid named 'heat' \(grids: (?=.*'temperature' \(float\))(?=.*'density' \(float\))"
                                 r"(?=.*'flags' \(int32\))"):
        read_volume(both, grid="heat")
    with raises_naming(both, r"grid 'flags' holds int32"):
        read_volume(both, grid="flags")
    two = tmp_path / "two.vdb"
    vdb.write(str(two), grids=[grid(vdb.FloatGrid, "a", 1.0), grid(vdb.DoubleGrid, "b", 2.0)])
    with raises_naming(two, r"several float grids(?=.*'a' \(float\))(?=.*'b' \(double\))"):
        read_volume(two)
    assert read_volume(two, grid="b").data.dtype == np.float64
    ints = tmp_path / "ints.vdb"
    vdb.write(str(ints), grids=[grid(vdb.Int32Grid, "density", 4)])
    with raises_naming(ints, r"no float grid.*'density' \(int32\)"):
        read_volume(ints)


def test_vdb_empty_and_damaged(tmp_path, vdb, smoke):
    empty = tmp_path / "empty.vdb"
    g = vdb.FloatGrid(0.0)
    g.name = "density"
    vdb.write(str(empty), grids=[g])
    with raises_naming(empty, "empty"):
        read_volume(empty)
    good = (smoke / "vdb" / "smoke_0030_64x96x64.vdb").read_bytes()
    # cut inside the grid descriptors, inside the grid data, and a garbage file
    for cut in (100, 300, len(good) // 3, len(good) - 1):
        bad = tmp_path / f"cut_{cut}.vdb"
        bad.write_bytes(good[:cut])
        with raises_naming(bad, "truncated"):
            read_volume(bad)
    garbage = tmp_path / "garbage.vdb"
    garbage.write_bytes(b"not a volume at all" * 10)
    with raises_naming(garbage, "not an OpenVDB file"):
        read_volume(garbage)
    damaged = tmp_path / "damaged.vdb"
    body = bytearray(good)
    body[len(body) // 2:len(body) // 2 + 4000] = bytes(4000)  # zeroed compressed leaf data
    damaged.write_bytes(bytes(body))
    with raises_naming(damaged, "unreadable VDB"):
        read_volume(damaged)


def test_import_openvdb_without_bpy():
    import subprocess
    import sys

    code = ("import sys; from neuvol.core.volume.files import import_openvdb; m = import_openvdb(); "
            "assert 'bpy' not in sys.modules; print(m.LIBRARY_VERSION)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    require("no OpenVDB module" not in out.stderr, "OpenVDB")
    assert out.returncode == 0, out.stderr


def test_missing_openvdb_says_how_to_install(monkeypatch, tmp_path):
    import importlib
    import importlib.util

    real_import = importlib.import_module
    monkeypatch.setattr(importlib, "import_module",
                        lambda name: (_ for _ in ()).throw(ImportError(name)) if name == "openvdb"
                        else real_import(name))
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(NeuvolError, match=r"no OpenVDB module \(outside Blender, install Blender's bpy module: pip install bpy=="):
        import_openvdb()
    path = tmp_path / "x.vdb"
    path.write_bytes(b"x")
    with raises_naming(path, "needs OpenVDB"):
        read_volume(path)


# ------------------------------------------------------------------------------- errors


def test_read_errors_name_the_file(tmp_path, volumes):
    missing = tmp_path / "gone_8x8x8_uint8.raw"
    with raises_naming(missing, "does not exist"):
        read_volume(missing)
    with raises_naming(tmp_path, "not a file"):
        read_volume(tmp_path)
    odd = tmp_path / "volume.nii"
    odd.write_bytes(b"\0" * 8)
    with raises_naming(odd, "unknown volume file extension"):
        read_volume(odd)
    int32 = tmp_path / "v_2x2x2_int32.raw"
    int32.write_bytes(b"\0" * 32)
    with raises_naming(int32, "unknown dtype 'int32'"):
        read_volume(int32)
    raw8 = tmp_path / "v_2x2x2_uint8.raw"
    raw8.write_bytes(b"\1" * 9)
    with raises_naming(raw8, "expected 8 bytes, the file has 9"):
        read_volume(raw8)
    with raises_naming(raw8, "unknown dtype 'complex64'"):
        read_volume(raw8, dtype=np.complex64)
    short = tmp_path / "fuel_64x33x32_uint8.raw"
    short.write_bytes((volumes / "fuel_64x33x32_uint8.raw").read_bytes()[:-100])
    with raises_naming(short, "truncated.*needs 67584 bytes, the file has 67484"):
        read_volume(short)
    nodims = tmp_path / "scan.raw"
    nodims.write_bytes(b"\0" * 8)
    with raises_naming(nodims, "no dims"):
        read_volume(nodims)
    nodtype = tmp_path / "scan_2x2x2.raw"
    nodtype.write_bytes(b"\0" * 8)
    with raises_naming(nodtype, "no dtype"):
        read_volume(nodtype)
    assert read_volume(nodtype, dtype="uint8").dims == (2, 2, 2)
    with raises_naming(nodims, "three positive"):
        read_volume(nodims, shape=(2, 0, 4), dtype="uint8")
    with raises_naming(raw8, "byteorder"):
        read_volume(raw8, byteorder="middle")


def test_read_npy_errors(tmp_path):
    flat = tmp_path / "flat.npy"
    np.save(flat, np.ones((4, 4), np.float32))
    with raises_naming(flat, "expected a 3D"):
        read_volume(flat)
    objects = tmp_path / "objects.npy"
    np.save(objects, np.array([[[None]]], dtype=object), allow_pickle=True)
    with raises_naming(objects, "Python objects"):
        read_volume(objects)
    ints = tmp_path / "ints.npy"
    np.save(ints, np.ones((2, 2, 2), np.int64))
    with raises_naming(ints, "unknown dtype 'int64'"):
        read_volume(ints)
    cut = tmp_path / "cut.npy"
    np.save(cut, np.ones((8, 8, 8), np.float32))
    cut.write_bytes(cut.read_bytes()[:-10])
    with raises_naming(cut, "truncated or not a valid .npy"):
        read_volume(cut)
    with raises_naming(flat, "shape= applies only to .raw"):
        read_volume(flat, shape=(4, 4, 1))


def test_non_finite_values_are_counted(tmp_path):
    data = np.ones((3, 4, 5), np.float32)
    data[0, 0, 0] = np.nan
    data[1, 2, 3] = np.inf
    data[2, 3, 4] = -np.inf
    path = tmp_path / "bad_5x4x3_float32.raw"
    write_volume(path, data)
    with raises_naming(path, r"3 of 60 values are not finite \(1 NaN, 2 Inf\)"):
        read_volume(path)


def test_constant_volume_is_accepted(tmp_path):
    path = tmp_path / "const_4x4x4_uint8.raw"
    write_volume(path, np.full((4, 4, 4), 7, np.uint8))
    assert read_volume(path).value_range() == (7.0, 7.0)


def test_write_errors_leave_nothing(tmp_path):
    data = np.zeros((2, 3, 4), np.uint8)
    cases = [
        (tmp_path / "v_4x3x2_uint8.txt", data, "unknown volume file extension"),
        (tmp_path / "v_4x3x2_uint8.raw", np.zeros((3, 4), np.uint8), "3D"),
        (tmp_path / "v_4x3x3_uint8.raw", data, "says 4x3x3 but the data is 4x3x2"),
        (tmp_path / "v_4x3x2_int16.raw", data, "says int16 but the data is uint8"),
        (tmp_path / "v.raw", data.astype(np.int64), "unknown dtype 'int64'"),
        (tmp_path / "nodir" / "v.raw", data, "does not exist"),
    ]
    for path, payload, match in cases:
        with raises_naming(path, match):
            write_volume(path, payload)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("ext", [".raw", ".npy", ".vdb"])
def test_failed_write_keeps_existing_file(tmp_path, monkeypatch, request, ext):
    if ext == ".vdb":
        target_module, name = request.getfixturevalue("vdb"), "write"
    else:
        target_module, name = files, "_write_bytes" if ext == ".raw" else "_write_npy"
    path = tmp_path / f"keep{ext}"
    old = np.full((2, 2, 2), 5.0, np.float32)
    write_volume(path, old)
    before = path.read_bytes()
    real = getattr(target_module, name)

    def half_then_fail(tmp, *args, **kwargs):
        real(tmp, *args, **kwargs)
        with open(tmp, "r+b") as f:
            f.truncate(3)
        raise OSError("No space left on device")

    monkeypatch.setattr(target_module, name, half_then_fail)
    with raises_naming(path, "could not write.*No space left"):
        write_volume(path, np.ones((2, 2, 2), np.float32))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_write_replaces_existing_file(tmp_path):
    path = tmp_path / "v_2x2x2_uint8.raw"
    write_volume(path, np.zeros((2, 2, 2), np.uint8))
    write_volume(path, np.full((2, 2, 2), 3, np.uint8))
    assert path.read_bytes() == b"\3" * 8


def test_vdb_write_rejects_non_affine_transform(tmp_path, vdb):
    path = tmp_path / "v.vdb"
    m = np.eye(4)
    m[3, 0] = 0.5
    with raises_naming(path, "affine"):
        write_volume(path, np.ones((2, 2, 2), np.float32), index_to_world=m)
    assert not path.exists()


def test_npz_holds_a_whole_volume(tmp_path):
    """The hand-over format between Blender (which has OpenVDB) and a training Python (which may
    not): data, placement, grid name and the original file come back unchanged."""
    m = np.eye(4)
    m[:3, :3] = np.diag([0.5, 0.25, 2.0])
    m[:3, 3] = [1.0, -2.0, 3.0]
    for dtype in ("uint8", "int16", "float32", "float64"):
        data = (np.arange(60).reshape(3, 4, 5) % 7).astype(dtype)
        path = tmp_path / f"v_{dtype}.npz"
        write_volume(path, Volume(data, m, source="/caches/smoke_0007.vdb"), grid_name="temperature")
        back = read_volume(path)
        assert back.data.dtype == data.dtype and np.array_equal(back.data, data)
        np.testing.assert_array_equal(back.index_to_world, m)
        assert back.grid_name == "temperature" and back.source == "/caches/smoke_0007.vdb"
    empty = tmp_path / "empty.npz"
    write_volume(empty, Volume(np.zeros((0, 0, 0), np.float32), m))
    assert read_volume(empty, allow_empty=True).dims == (0, 0, 0)
    with raises_naming(empty, "empty"):
        read_volume(empty)


def test_npz_damage_is_refused_before_allocating(tmp_path):
    import zipfile

    good = tmp_path / "good.npz"
    write_volume(good, np.ones((4, 4, 4), np.float32))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:200])
    with raises_naming(truncated, "truncated or not a valid .npz"):
        read_volume(truncated)
    # A header that claims 10^12 voxels in a tiny member: refused by size, nothing allocated.
    huge = tmp_path / "huge.npz"
    header = b"{'descr': '<f4', 'fortran_order': False, 'shape': (10000, 10000, 10000), }"
    header += b" " * (117 - len(header)) + b"\n"
    with zipfile.ZipFile(huge, "w") as z:
        z.writestr("data.npy", b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + b"\0" * 16)
        z.writestr("index_to_world.npy", b"")
    with raises_naming(huge, "does not match its size|not a valid"):
        read_volume(huge)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, data=np.array([object()], dtype=object), index_to_world=np.eye(4))
    with raises_naming(pickled, "Python objects"):
        read_volume(pickled)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.ones(3))
    with raises_naming(foreign, "not a neuvol volume"):
        read_volume(foreign)
