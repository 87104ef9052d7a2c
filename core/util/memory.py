"""How much memory a compress run may use and did use: `--memory-limit` and the reported peak.

The limit sizes what scales with the input (the working set of frames, core/train/working_set.py);
what does not (PyTorch, numba, the network, a batch) is measured as the process's resident set
when training starts and a fixed allowance for the training step.
"""
from __future__ import annotations

import os
import re
import resource
import sys

from ..errors import NeuvolError

DEFAULT_FRACTION = 0.5  # of physical RAM: room for Blender, a browser, the OS cache
STEP_ALLOWANCE = 256 << 20  # a training step (batch 16384), the optimiser, evaluation slabs: ~180 MiB measured

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgt]?)i?b?\s*$", re.IGNORECASE)


def parse_size(text: str) -> int:
    """Bytes from `8G`, `512M`, `1.5GiB` or a plain byte count (units are powers of 1024)."""
    m = _SIZE.match(str(text))
    if not m:
        raise NeuvolError(f"--memory-limit {text!r}: not a size like 8G, 512M or 2000000000")
    value = int(float(m[1]) * _UNITS[m[2].lower()])
    if value <= 0:
        raise NeuvolError(f"--memory-limit {text!r}: must be positive")
    return value


def physical_memory() -> int:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def default_limit() -> int:
    return int(physical_memory() * DEFAULT_FRACTION)


def resident_bytes() -> int:
    """The process's resident set now."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return peak_resident_bytes()


def peak_resident_bytes() -> int:
    """The process's peak resident set so far (what a batch system's memory accounting sees)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


def network_training_bytes(cfg, keyframes: int = 1) -> int:
    """float32 parameters, their gradients, Adam's two moments and the best epoch's copy."""
    latent = keyframes * cfg.latent_features * cfg.latent_res[0] * cfg.latent_res[1] * cfg.latent_res[2]
    return 5 * 4 * (cfg.parameter_count() + latent)


def mib(n: int) -> str:
    return f"{n / (1 << 20):.0f} MiB"
