"""Rate–distortion choice under a byte budget: how many coded bits per latent value, and how many
latent features, to train for.

A budget can buy a coarse grid of precise values or a fine grid of cheap ones, of few features
or many; which is better depends on the volume (benchmarks/compression.py, "bits per value").
So before the real training, each candidate gets a short proxy fit — the same trainer, grid
sized for that rate and feature count, steered to it — and the one whose proxy ends with the
highest PSNR on its training samples (measured on the rounded grid, in the last part of its
schedule; plain wins a tie) trains for the rest of the time. The first round tries every rate
of SEARCH_BITS, plain 8-bit grids among them (asset format 1's way, so the search can fall back
to what a release before the rate term gave) at the configured feature count; the second tries
the other FEATURE_CHOICES at the winning rate (the budget then gives the grid fewer or more
texels).
The proxies' time is part of the time limit, so `--time-limit` still bounds the whole run, and
their epochs are reported as progress (the bar covers the whole run). A stop requested during
the search keeps the best proxy trained so far: a complete asset at the budget.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

SEARCH_BITS: tuple[float | None, ...] = (None, 1.0, 1.5, 2.0, 3.0)
"""Coded bits per latent value to try; None is a plain 8-bit grid."""
FEATURE_CHOICES = (16, 32)
"""Latent feature counts (multiples of 16, for the TensorCore kernel) tried at the winning rate."""
# No margin for plain grids: one of 0.5 dB (from the proxies' seed-to-seed spread on hydrogen
# 1:100) made mni152 1:30 train plain, its 2-bit proxy being 0.42 dB ahead; trained for 300 s,
# 2 bits gave 39.74 dB and plain 37.21. A short proxy underrates a rate-trained grid, which at
# the same budget has 2-4x the texels of a plain one to train (docs/training.md, "Search").
DEFAULT_BITS = 2.0  # without a search (no size target, or too little time for proxies)
SEARCH_SHARE = 0.2  # of the time limit (or epochs) the proxies take together
MIN_PROXY_SECONDS = 4.0
MIN_PROXY_EPOCHS = 2


@dataclass
class Proxy:
    bits: float | None  # None: plain
    features: int
    latent_res: tuple[int, int, int]
    psnr_db: float
    seconds: float


@dataclass
class Outcome:
    """The search's answer: the bits (None: plain) and latent features to train for, every
    proxy, and the best proxy's network (config, RateSettings or None, TrainResult), which a
    run stopped during the search keeps. features None: the configured network's."""

    bits: float | None
    features: int | None = None
    proxies: list[Proxy] = field(default_factory=list)
    best: tuple | None = None

    @property
    def seconds(self) -> float:
        return sum(p.seconds for p in self.proxies)


def _other_features(features: int, vary_features: bool) -> tuple[int, ...]:
    """The second round's feature counts."""
    return tuple(f for f in FEATURE_CHOICES if f != features) if vary_features else ()


def candidates(features: int, vary_features: bool = True) -> int:
    """How many proxies a search for a network of `features` latent features runs at most."""
    return len(SEARCH_BITS) + len(_other_features(features, vary_features))


def proxy_settings(ts, count: int):
    """TrainSettings for one of `count` proxies, or None when the run is too short to afford them."""
    if ts.time_limit is not None:
        share = ts.time_limit * SEARCH_SHARE / count
        return replace(ts, time_limit=share) if share >= MIN_PROXY_SECONDS else None
    epochs = int(ts.epochs * SEARCH_SHARE / count)
    return replace(ts, epochs=epochs) if epochs >= MIN_PROXY_EPOCHS else None


def search(ts, features: int, sized: Callable, fit: Callable, on_phase: Callable | None = None,
           should_stop: Callable[[], bool] | None = None, vary_features: bool = True) -> Outcome:
    """The best candidate. `features`: the configured network's latent features (kept unless
    `vary_features`).
    `sized(bits, features)` gives the network config and RateSettings (None for plain) for that
    rate and feature count (raising NeuvolError if the budget cannot hold it); `fit(cfg,
    train_settings, start, span)` runs the trainer, reporting progress as the fraction
    start + span · its own, and returns its TrainResult."""
    from .errors import NeuvolError
    from .trainer import Phase

    count = candidates(features, vary_features)
    proxy = proxy_settings(ts, count)
    out = Outcome(DEFAULT_BITS)
    if proxy is None:
        return out
    span = SEARCH_SHARE / count
    scores: list[float] = []

    def attempt(bits: float | None, feats: int) -> bool:
        """Fit one proxy; False once a stop was requested."""
        if should_stop is not None and should_stop():
            return False
        try:
            cfg, rate = sized(bits, feats)
        except NeuvolError:
            return True  # the budget has no room for a grid at this rate and feature count
        if on_phase is not None:
            what = "plain 8-bit grid" if bits is None else f"{bits:g} bits per latent value"
            on_phase(Phase("search", f"{what}, {feats} features, grid {'x'.join(map(str, cfg.latent_res))}"))
        result = fit(cfg, replace(proxy, rate=rate), len(scores) * span, span)
        out.proxies.append(Proxy(bits, feats, cfg.latent_res, round(result.psnr_estimate_db, 3),
                                 round(result.seconds, 2)))
        if not scores or result.psnr_estimate_db > max(scores):
            out.bits, out.features, out.best = bits, feats, (cfg, rate, result)
        scores.append(result.psnr_estimate_db)
        return True

    for bits in SEARCH_BITS:
        if not attempt(bits, features):
            return out
    winner = out.bits
    for feats in _other_features(features, vary_features):
        if not attempt(winner, feats):
            break
    return out
