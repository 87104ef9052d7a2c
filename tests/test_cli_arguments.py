"""The compress arguments have one owner (core/cli/arguments.py): a program that starts
`neuvol compress` (the Blender add-on) says what it wants as CompressSettings, and
`compress_argv` turns them into arguments that the real parser turns back into exactly those
settings. Every CompressSettings field is either said that way or refused."""
from __future__ import annotations

from dataclasses import fields, replace

import pytest

from neuvol.core import CompressSettings, NetworkConfig
from neuvol.core.cli import build_parser
from neuvol.core.cli.arguments import compress_argv, compress_settings


def round_trip(settings: CompressSettings, sequence: bool = False, **reading) -> CompressSettings:
    argv = compress_argv("in.raw" if not sequence else "f_####.npz", "out.nvol", settings, sequence=sequence,
                         **reading)
    return compress_settings(build_parser().parse_args(argv), sequence)


SEQUENCE = NetworkConfig(time_encoding="direct")
CHANGED = {  # a value other than the default for every field the arguments can say
    "ratio": 37.5, "max_bytes": 12345, "epochs": 7, "time_limit": 12.5, "lr": 0.003, "loss": "l2",
    "sampling": "adaptive", "seed": 3, "device": "cpu", "threads": 1, "memory_limit": 3 << 30,
    "full_evaluation": True, "latent_bits": 1.5, "search_features": False,
}


@pytest.mark.parametrize("name", [f.name for f in fields(CompressSettings)])
def test_every_field_is_said_exactly_or_refused(name):
    default = CompressSettings()
    if name in CHANGED:
        settings = replace(default, **{name: CHANGED[name]})
        assert round_trip(settings) == settings
    elif name == "network":
        settings = replace(default, network=NetworkConfig(channels=48, hidden_layers=4, latent_features=32,
                                                          activation="sine"), search_features=False)
        assert round_trip(settings) == settings
    elif name in ("keyframe_every", "train_every"):
        settings = replace(default, network=SEQUENCE, **{name: 4})
        assert round_trip(settings, sequence=True, frames="0-20:2") == settings
        with pytest.raises(ValueError, match="one volume"):
            compress_argv("in.raw", "out.nvol", replace(default, **{name: 4}))
    else:  # batch_size, latent_step: no argument sets them
        with pytest.raises(ValueError, match=name):
            compress_argv("in.raw", "out.nvol", replace(default, **{name: getattr(default, name) * 2}))


def test_a_whole_run_round_trips():
    settings = CompressSettings(ratio=200, time_limit=900, network=SEQUENCE, keyframe_every=10, train_every=2,
                                latent_bits="plain", device="auto")
    assert round_trip(settings, sequence=True, frames="0-59") == settings
    settings = CompressSettings(max_bytes=4096, epochs=15, latent_bits=3.0, seed=5)
    assert round_trip(settings, shape=(4, 5, 6), dtype="uint16") == settings


def test_reading_options_reach_the_parser():
    argv = compress_argv("in.raw", "out.nvol", CompressSettings(ratio=10), shape=(4, 5, 6), dtype="uint16",
                         grid="temperature", snapshot_every=3.0, progress="jsonl")
    parsed = build_parser().parse_args(argv)
    assert (parsed.shape, parsed.dtype, parsed.grid, parsed.snapshot_every, parsed.progress) == \
        ([4, 5, 6], "uint16", "temperature", 3.0, "jsonl")


def test_what_the_command_line_cannot_say_is_refused():
    with pytest.raises(ValueError, match="network"):
        compress_argv("in.raw", "out.nvol", CompressSettings(network=NetworkConfig(latent_res=(8, 8, 8))))
    with pytest.raises(ValueError, match="time encoding"):
        compress_argv("in.raw", "out.nvol", CompressSettings(network=SEQUENCE))  # a sequence's network, one volume
    with pytest.raises(ValueError, match="both"):
        compress_argv("in.raw", "out.nvol", CompressSettings(ratio=10, max_bytes=100))
    with pytest.raises(ValueError, match="search"):  # other latent features only without the feature search
        compress_argv("in.raw", "out.nvol", CompressSettings(network=NetworkConfig(latent_features=32)))
