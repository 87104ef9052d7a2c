"""The command line's arguments for reading volumes and for `neuvol compress`, owned here: the
parser's definition, what the compress arguments mean (`compress_settings`: the
`CompressSettings` they ask for) and the way back (`compress_argv`: the arguments that ask for a
given `CompressSettings`), for a program that runs `neuvol compress` in another process, as the
Blender add-on does. tests/test_cli_arguments.py round-trips the two.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

from ..errors import NeuvolError
from ..model.config import ACTIVATIONS, NetworkConfig
from ..pipeline.settings import CompressSettings
from ..train.settings import DEVICES, LOSSES, SAMPLINGS
from ..util.choices import help_text, values
from ..util.memory import parse_size
from ..volume.files import DTYPES
from ..volume.volume import DEFAULT_GRID

PROGRESS = ("bar", "jsonl", "none")
TIME_ENCODINGS = ("latent", "direct")  # what a sequence may choose; a single volume's is "none"
DEFAULT_TIME_ENCODING = "direct"


def add_volume_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("reading volumes (when the file name does not say)")
    g.add_argument("--shape", type=int, nargs=3, metavar=("X", "Y", "Z"), help="dims of a .raw file, x fastest")
    g.add_argument("--dtype", choices=tuple(DTYPES), help="voxel type of a .raw file")
    g.add_argument("--byteorder", choices=("little", "big"), default="little", help="byte order of a .raw file")
    g.add_argument("--grid", help=f"VDB grid name (default: {DEFAULT_GRID}, or the only float grid)")


def add_frames_argument(p) -> None:
    p.add_argument("--frames", metavar="A-B[:STEP]",
                   help="source frames of a sequence pattern, e.g. 0-59, 0-59:2 or 3,5,7-9 (default: all files)")


def latent_bits(text: str) -> float | str:
    """auto, plain or a number; core/pipeline/compress.py checks the number's range."""
    if text in ("auto", "plain"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, plain or a number of bits, got {text!r}") from None


def add_compress_parser(sub) -> argparse.ArgumentParser:
    c = sub.add_parser("compress", help="train an asset from a volume (.raw, .npy, .vdb)")
    c.add_argument("input")
    c.add_argument("-o", "--output", required=True, help="asset file (.nvol)")
    size = c.add_mutually_exclusive_group()
    size.add_argument("--ratio", type=float, help="target compression ratio (source bytes / asset bytes)")
    size.add_argument("--max-bytes", type=int, help="largest asset file size in bytes")
    c.add_argument("--time-limit", type=float, help="seconds of training; stops cleanly and keeps the best model")
    c.add_argument("--epochs", type=int, help="epochs (default 200, or unlimited within --time-limit)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--device", choices=values(DEVICES), default="auto", help=help_text(DEVICES))
    c.add_argument("--threads", type=int, help="CPU threads for training (default: all cores)")
    c.add_argument("--lr", type=float, default=0.01, help="Adam learning rate (paper: 0.01)")
    c.add_argument("--loss", choices=values(LOSSES), default="l1", help=help_text(LOSSES))
    c.add_argument("--sampling", choices=values(SAMPLINGS), default="uniform", help=help_text(SAMPLINGS))
    n = c.add_argument_group("network (defaults: the paper's recommended 3x32 + output, F=16)")
    n.add_argument("--channels", type=int, default=NetworkConfig.channels)
    n.add_argument("--layers", type=int, default=NetworkConfig.hidden_layers, help="hidden layers")
    n.add_argument("--latent-features", type=int, default=None,
                   help=f"channels of the latent grid, a multiple of 16 (default {NetworkConfig.latent_features}; "
                        "under --latent-bits auto the search may choose another unless this is given)")
    n.add_argument("--activation", choices=ACTIVATIONS, default=NetworkConfig.activation)
    n.add_argument("--latent-bits", type=latent_bits, default="auto", metavar="auto|plain|BITS",
                   help="mean coded bits per latent value to train the grid for (quantisation-aware, with a rate "
                        "term); auto: bits (or plain) and latent features chosen by a short search under "
                        "--ratio/--max-bytes (else 2 bits), plain for sequences; plain: 8-bit min/max grids "
                        "without a rate term")
    c.add_argument("--progress", choices=PROGRESS, default="bar",
                   help="bar on a terminal's stderr, or JSON lines on stdout for programs (which may "
                        "send 'stop' on stdin to stop early and keep the best model)")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.add_argument("--memory-limit", metavar="SIZE",
                   help="memory the run may use, e.g. 8G or 500M (default: half the RAM); a long sequence "
                        "then trains from a rotating working set of frames")
    c.add_argument("--full-evaluation", action="store_true",
                   help="measure a sequence at every voxel of every frame (default: a random subset "
                        "with a 95%% confidence interval, so the run ends soon after --time-limit)")
    c.add_argument("--snapshot-every", type=float, default=0.0, metavar="SECONDS",
                   help="while training, save the network so far every SECONDS beside the output "
                        "(NAME.training.nvol, removed at the end) for a viewer to show; 0: off")
    t = c.add_argument_group("sequences (INPUT is name_####.vdb, name_%%04d.vdb or a directory of frames)")
    add_frames_argument(t)
    t.add_argument("--keyframe-every", type=int,
                   help=f"a latent grid every K-th frame, and at the last (default {CompressSettings.keyframe_every})")
    t.add_argument("--train-every", type=int,
                   help=f"train on every N-th frame and the keyframes (default {CompressSettings.train_every}: all)")
    t.add_argument("--time-encoding", choices=TIME_ENCODINGS,
                   help=f"{DEFAULT_TIME_ENCODING} (default): keyframe grids plus time as a network input; "
                        "latent: keyframe grids only")
    add_volume_arguments(c)
    return c


def compress_settings(args: argparse.Namespace, sequence: bool) -> CompressSettings:
    """The CompressSettings `neuvol compress` arguments ask for (`sequence`: the input is one)."""
    if not sequence:
        given = [o for o, v in (("--keyframe-every", args.keyframe_every), ("--train-every", args.train_every),
                                ("--time-encoding", args.time_encoding)) if v is not None]
        if given:
            raise NeuvolError(f"{args.input}: {given[0]} applies to sequences (a name_####.vdb pattern or a directory)")
    features = NetworkConfig.latent_features if args.latent_features is None else args.latent_features
    network = NetworkConfig(channels=args.channels, hidden_layers=args.layers, latent_features=features,
                            activation=args.activation,
                            time_encoding=(args.time_encoding or DEFAULT_TIME_ENCODING) if sequence else "none")
    default = CompressSettings()
    return CompressSettings(
        ratio=args.ratio, max_bytes=args.max_bytes, network=network, epochs=args.epochs,
        time_limit=args.time_limit, lr=args.lr, loss=args.loss, sampling=args.sampling, seed=args.seed,
        device=args.device, threads=args.threads,
        keyframe_every=args.keyframe_every or default.keyframe_every,
        train_every=args.train_every or default.train_every,
        memory_limit=parse_size(args.memory_limit) if args.memory_limit is not None else None,
        full_evaluation=args.full_evaluation, latent_bits=args.latent_bits,
        search_features=args.latent_features is None)


# CompressSettings fields no argument sets: compress_argv refuses settings that differ there.
_NOT_ARGUMENTS = ("batch_size", "latent_step")


def compress_argv(source: str, output: str, settings: CompressSettings, *, sequence: bool = False,
                  frames: str | None = None, shape: tuple[int, int, int] | None = None, dtype: str | None = None,
                  grid: str | None = None, progress: str = "jsonl", snapshot_every: float = 0.0) -> list[str]:
    """`neuvol compress` arguments (after the program name) that train `source` into `output`
    with exactly `settings`: `compress_settings` of their parse gives `settings` back.

    `sequence`: `source` is a frame pattern (with `frames`, A-B[:STEP] text, its frames);
    `shape`/`dtype`/`grid`: how to read it; `progress`: bar, jsonl or none. Settings the command
    line cannot express (a batch size, a latent step, a network that is not the configurable
    part of NetworkConfig) are a ValueError: a caller's bug, not a user's mistake."""
    default = CompressSettings()
    fixed = [f for f in _NOT_ARGUMENTS if getattr(settings, f) != getattr(default, f)]
    net = settings.network
    plain_net = replace(net, channels=NetworkConfig.channels, hidden_layers=NetworkConfig.hidden_layers,
                        latent_features=NetworkConfig.latent_features, activation=NetworkConfig.activation,
                        time_encoding="none")
    if plain_net != NetworkConfig():
        fixed.append("network (only channels, layers, latent features, activation and time encoding)")
    if (net.time_encoding != "none") != sequence:
        fixed.append(f"network time encoding {net.time_encoding!r} for {'a sequence' if sequence else 'one volume'}")
    if not sequence and (settings.keyframe_every, settings.train_every) != (default.keyframe_every,
                                                                            default.train_every):
        fixed.append("keyframe_every/train_every for one volume")
    if settings.ratio is not None and settings.max_bytes is not None:
        fixed.append("both ratio and max_bytes")
    if progress not in PROGRESS:
        fixed.append(f"progress {progress!r}")
    if fixed:
        raise ValueError(f"neuvol compress cannot be told: {', '.join(fixed)}")

    argv = ["compress", str(source), "-o", str(output)]
    if settings.ratio is not None:
        argv += ["--ratio", repr(float(settings.ratio))]
    if settings.max_bytes is not None:
        argv += ["--max-bytes", str(int(settings.max_bytes))]
    options = {"--time-limit": settings.time_limit, "--epochs": settings.epochs, "--threads": settings.threads,
               "--memory-limit": settings.memory_limit}
    argv += [a for flag, v in options.items() if v is not None for a in (flag, repr(v) if isinstance(v, float) else str(v))]
    argv += ["--seed", str(settings.seed), "--device", settings.device, "--lr", repr(float(settings.lr)),
             "--loss", settings.loss, "--sampling", settings.sampling, "--channels", str(net.channels),
             "--layers", str(net.hidden_layers), "--activation", net.activation, "--latent-bits",
             settings.latent_bits if isinstance(settings.latent_bits, str) else repr(float(settings.latent_bits))]
    if not settings.search_features:
        argv += ["--latent-features", str(net.latent_features)]
    elif net.latent_features != NetworkConfig.latent_features:
        raise ValueError("latent features other than the default are kept only without the search "
                         "(search_features=False)")
    if settings.full_evaluation:
        argv.append("--full-evaluation")
    argv += ["--progress", progress]
    if snapshot_every > 0:
        argv += ["--snapshot-every", repr(float(snapshot_every))]
    if sequence:
        argv += ["--keyframe-every", str(settings.keyframe_every), "--train-every", str(settings.train_every),
                 "--time-encoding", net.time_encoding]
        if frames:
            argv += ["--frames", frames]
    elif frames:
        raise ValueError("frames are for a sequence")
    if shape is not None:
        argv += ["--shape", *(str(int(n)) for n in shape)]
    if dtype:
        argv += ["--dtype", dtype]
    if grid:
        argv += ["--grid", grid]
    return argv
