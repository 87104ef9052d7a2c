"""Sequence input: frame patterns, directories, frame lists, gaps, and frames in one world box."""
from pathlib import Path

import numpy as np
import pytest

from neuvol.core.errors import NeuvolError
from neuvol.core.volume.sequence import (find_frames, is_sequence, parse_frames, parse_pattern, place_in_box,
                                     read_sequence)
from neuvol.core.volume.files import read_volume, write_volume
from support.cli import SMOKE


def _frames(folder: Path, name: str, numbers, shape=(4, 5, 6)) -> None:
    for n in numbers:
        np.save(folder / name.format(n), np.full(shape, float(n), np.float32))


@pytest.mark.parametrize("text, prefix, width, suffix", [
    ("cache/smoke_####_64x96x64.vdb", "cache/smoke_", 4, "_64x96x64.vdb"),
    ("cache/smoke_%04d.vdb", "cache/smoke_", 4, ".vdb"),
    ("f%d.npy", "f", 0, ".npy"),
    ("frame_##.raw", "frame_", 2, ".raw"),
])
def test_patterns_name_one_frame_slot(text, prefix, width, suffix):
    p = parse_pattern(text)
    assert (p.prefix, p.width, p.suffix) == (prefix, width, suffix)
    assert is_sequence(text)
    assert p.path(7).name == Path(prefix).name + (f"{7:0{width}d}" if width else "7") + suffix


@pytest.mark.parametrize("text, why", [("smoke_0001.vdb", "no frame-number slot"),
                                       ("a_##_%04d.vdb", "more than one")])
def test_patterns_without_exactly_one_slot_are_refused(text, why):
    with pytest.raises(NeuvolError, match=why):
        parse_pattern(text)


def test_frame_lists():
    assert parse_frames("0-59") == list(range(60))
    assert parse_frames("0-10:5") == [0, 5, 10]
    assert parse_frames("7-9, 3,5") == [3, 5, 7, 8, 9]
    for bad, why in (("5-3", "upwards"), ("a-b", "is not"), ("1,1", "twice"), ("0-4:0", "upwards")):
        with pytest.raises(NeuvolError, match=why):
            parse_frames(bad)


def test_discovery_takes_every_file_of_the_pattern_and_strict_padding(tmp_path):
    _frames(tmp_path, "f_{:04d}.npy", [0, 2, 4, 6])
    np.save(tmp_path / "f_01.npy", np.zeros((4, 5, 6), np.float32))  # not 4-digit padded: not frame 1
    pattern, found = find_frames(tmp_path / "f_####.npy")
    assert [n for n, _ in found] == [0, 2, 4, 6]  # saved every 2nd frame: a sequence, not gaps
    seq = read_sequence(tmp_path / "f_%04d.npy", frames=[2, 6])
    assert seq.frames == [2, 6] and seq.data.shape == (2, 4, 5, 6)
    assert seq.data[1].min() == seq.data[1].max() == 6.0


def test_a_gap_or_a_missing_listed_frame_names_the_file(tmp_path):
    _frames(tmp_path, "f_{:04d}.npy", [0, 1, 3])
    with pytest.raises(NeuvolError, match=r"f_0002\.npy: frame 2 is missing"):
        find_frames(tmp_path / "f_####.npy")
    with pytest.raises(NeuvolError, match=r"f_0005\.npy: frame 5 is missing"):
        read_sequence(tmp_path / "f_####.npy", frames=[0, 5])


def test_an_unreadable_frame_names_the_frame_and_the_file(tmp_path):
    _frames(tmp_path, "f_{:04d}.npy", [0, 1, 2])
    (tmp_path / "f_0001.npy").write_bytes(b"\x93NUMPY damaged")
    with pytest.raises(NeuvolError, match=r"^frame 1: .*f_0001\.npy: truncated or not a valid \.npy"):
        read_sequence(tmp_path / "f_####.npy")


def test_a_directory_is_a_sequence_by_the_number_that_varies(tmp_path):
    _frames(tmp_path, "smoke_{:04d}_4x5x6.npy", [10, 11, 12])
    seq = read_sequence(tmp_path)
    assert seq.frames == [10, 11, 12] and seq.dims == (6, 5, 4)
    (tmp_path / "other_0001.npy").write_bytes(b"")
    with pytest.raises(NeuvolError, match="do not follow one naming pattern"):
        read_sequence(tmp_path)


def test_frames_with_different_active_boxes_share_one_world_box(tmp_path):
    """VDB frames keep only their active box; the sequence box is their union on the lattice."""
    m = np.diag([0.5, 0.5, 0.5, 1.0])
    m[:3, 3] = (10.0, -2.0, 3.0)
    a = np.zeros((12, 10, 8), np.float32)
    a[2:4, 1:3, 1:2] = 1.0  # z 2-3, y 1-2, x 1
    b = np.zeros((12, 10, 8), np.float32)
    b[7:11, 5:9, 3:7] = 2.0
    write_volume(tmp_path / "s_0000.vdb", a, index_to_world=m)
    write_volume(tmp_path / "s_0001.vdb", b, index_to_world=m)
    seq = read_sequence(tmp_path / "s_####.vdb")
    assert seq.dims == (6, 8, 9)  # x 1..6, y 1..8, z 2..10
    assert np.allclose(seq.index_to_world[:3, 3], m[:3, :3] @ (1, 1, 2) + m[:3, 3])
    assert seq.frame_bytes == [read_volume(tmp_path / f"s_000{i}.vdb").nbytes for i in (0, 1)]
    for frame, dense in zip(seq.data, (a, b)):
        # every voxel sits at the same world position as in the dense original
        assert np.array_equal(frame, dense[2:11, 1:9, 1:7])
    with pytest.raises(NeuvolError, match="outside the asset's box"):
        read_sequence(tmp_path / "s_####.vdb", box=((4, 4, 4), seq.index_to_world))


@pytest.mark.parametrize("shift, why", [((0.25, 0, 0), "fraction of a voxel"), (None, "voxel size")])
def test_frames_on_different_lattices_are_refused(tmp_path, shift, why):
    v = np.ones((3, 3, 3), np.float32)
    m = np.eye(4)
    write_volume(tmp_path / "s_0000.vdb", v, index_to_world=m)
    m2 = np.eye(4)
    if shift is None:
        m2[:3, :3] *= 2
    else:
        m2[:3, 3] = shift
    write_volume(tmp_path / "s_0001.vdb", v, index_to_world=m2)
    with pytest.raises(NeuvolError, match=rf"s_0001\.vdb: frame 1 .*{why}"):
        read_sequence(tmp_path / "s_####.vdb")


def test_smoke_frames_land_where_their_own_files_put_them(shared_data):
    seq = read_sequence(shared_data / SMOKE, frames=[0, 5, 10])
    assert seq.frames == [0, 5, 10]
    for i, n in enumerate(seq.frames):
        one = read_volume(shared_data / SMOKE.replace("####", f"{n:04d}"))
        assert np.array_equal(place_in_box(one, seq.dims, seq.index_to_world).data, seq.data[i])
    assert seq.nbytes == sum(read_volume(p).nbytes for p in seq.paths)
    assert seq.dims[1] > read_volume(seq.paths[0]).dims[1]  # the plume grows: frame 0's box is smaller


def test_empty_frames_are_zeros_and_take_no_part_in_the_box(shared_data, tmp_path):
    """A smoke cache starts with empty frames (nothing emitted yet): they read as zeros in the
    union of the other frames' boxes and count 0 source bytes; a sequence of only empty frames is
    an error, and so is an empty single volume."""
    import shutil

    from neuvol.core.volume.volume import Volume

    for n in (20, 21):
        shutil.copy(shared_data / SMOKE.replace("####", f"{n:04d}"), tmp_path / f"s_{n:04d}.vdb")
    frame = read_volume(tmp_path / "s_0020.vdb")
    write_volume(tmp_path / "s_0019.vdb", Volume(np.zeros((4, 4, 4), np.float32), frame.index_to_world))
    both = read_sequence(tmp_path / "s_####.vdb", frames=[20, 21])
    seq = read_sequence(tmp_path / "s_####.vdb")
    assert seq.frames == [19, 20, 21] and seq.dims == both.dims and seq.frame_bytes[0] == 0
    assert not seq.data[0].any() and np.array_equal(seq.data[1:], both.data)
    np.testing.assert_allclose(seq.index_to_world, both.index_to_world)
    with pytest.raises(NeuvolError, match="s_0019.vdb: grid 'density' is empty"):
        read_volume(tmp_path / "s_0019.vdb")
    shutil.copy(tmp_path / "s_0019.vdb", tmp_path / "e_0001.vdb")
    shutil.copy(tmp_path / "s_0019.vdb", tmp_path / "e_0002.vdb")
    with pytest.raises(NeuvolError, match=r"e_####\.vdb: every frame is empty"):
        read_sequence(tmp_path / "e_####.vdb")
