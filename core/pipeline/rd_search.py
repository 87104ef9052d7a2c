"""Rate–distortion choice under a byte budget: how many coded bits per latent value, and how many
latent features, to train for.

A budget can buy a coarse grid of precise values or a fine grid of cheap ones, of few features
or many; which is better depends on the volume (benchmarks/compression.py, "bits per value").
So before the real training, candidates get short proxy fits: the same trainer, the grid sized
for that rate and feature count and steered to it, scored by the PSNR on its training samples
(on the rounded grid, in the last part of its schedule).

- **Screen.** Every rate of SEARCH_BITS at the configured feature count, plain 8-bit grids among
  them (asset format 1's way, so the search can fall back to what a release before the rate term
  gave); then the other FEATURE_CHOICES at the best rate (the budget gives that grid fewer or
  more texels).
- **Finals.** A short proxy judges a candidate early on its learning curve, and a rate-trained
  grid, with 2-4x the texels of a plain one at the same budget and a step that costs in
  proportion, is judged earliest: at heptane 1:30 plain led 3 bits by 0.77 dB after 10 s, by
  0.11 after 30 s, and trailed by 1.04 dB after the full run (docs/training.md, "Search"). So
  the best FINALISTS rates (each at its better feature count) fit again, LONG times longer, and
  the two fits give each one's gain per e-fold of epochs. The finalist whose curve, continued at
  that gain for LONG times its epochs again (the same time once more), ends highest trains (the
  first of equals: plain wins a tie).

The proxies' time is part of the time limit, so `--time-limit` still bounds the whole run, and
their epochs are reported as progress (the bar covers the whole run). A stop requested during
the search keeps the best proxy trained so far: a complete asset at the budget. A run too short
for the finals is chosen by the screen alone; one too short for the screen trains DEFAULT_BITS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

from ..errors import NeuvolError
from ..train.events import Phase

SEARCH_BITS: tuple[float | None, ...] = (None, 1.0, 1.5, 2.0, 3.0)
"""Coded bits per latent value to try; None is a plain 8-bit grid."""
FEATURE_CHOICES = (16, 32)
"""Latent feature counts (multiples of 16, for the TensorCore kernel) tried at the best rate."""
FINALISTS = 2  # rates fitted a second time
LONG = 3  # a finalist's second fit, in screen fits' lengths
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
    epochs: int
    continued_db: float | None = None  # a finalist's score: its curve continued (continued())


@dataclass
class Outcome:
    """The search's answer: the bits (None: plain) and latent features to train for, every
    proxy, and the best-trained proxy's network (config, RateSettings or None, TrainResult),
    which a run stopped during the search keeps. features None: the configured network's."""

    bits: float | None
    features: int | None = None
    proxies: list[Proxy] = field(default_factory=list)
    best: tuple | None = None

    @property
    def seconds(self) -> float:
        return sum(p.seconds for p in self.proxies)


def _other_features(features: int, vary_features: bool) -> tuple[int, ...]:
    """The screen's second feature counts."""
    return tuple(f for f in FEATURE_CHOICES if f != features) if vary_features else ()


def candidates(features: int, vary_features: bool = True) -> int:
    """How many screen proxies a search for a network of `features` latent features runs at most."""
    return len(SEARCH_BITS) + len(_other_features(features, vary_features))


def shortest_time_limit(screen: int, finalists: int = 0) -> float:
    """The shortest --time-limit whose search affords `screen` screen proxies and `finalists`
    finals, each screen proxy MIN_PROXY_SECONDS."""
    return MIN_PROXY_SECONDS * (screen + finalists * LONG) / SEARCH_SHARE


def plan(ts, screen: int) -> tuple[object | None, int]:
    """TrainSettings of one screen proxy (None when the run cannot afford a screen of `screen`)
    and how many finalists the run affords (0: the screen decides)."""
    for finalists in (FINALISTS, 0):
        units = screen + finalists * LONG
        if ts.time_limit is not None:
            if ts.time_limit >= shortest_time_limit(screen, finalists):
                return replace(ts, time_limit=ts.time_limit * SEARCH_SHARE / units), finalists
        else:
            epochs = int(ts.epochs * SEARCH_SHARE / units)
            if epochs >= MIN_PROXY_EPOCHS:
                return replace(ts, epochs=epochs), finalists
    return None, 0


def continued(short: Proxy, long: Proxy, final_epochs: float) -> float:
    """`long`'s PSNR carried on at the gain per e-fold of epochs that `short` to `long` measured
    (none when it measured a loss: noise, not a curve), for LONG times its epochs again (or to
    `final_epochs`, if sooner): where the same time once more would take it, the same span for
    every finalist. Not all the way to the final epochs: a learning curve flattens, so a straight
    line through two early points overshoots, the more the further it goes (hydrogen 1:30's
    3-bit finalist then outscored plain with 32 features, and trained to 60.01 dB against
    plain's 60.93). Not one measured step on either: a faster candidate's step is longer (engine
    1:30: 2 bits 10 to 22 epochs, 3 bits 10 to 28, at 6.3 and 6.4 dB per e-fold), and that
    alone had put 3 bits ahead; trained, 2 bits gave 45.82 dB, 3 bits 44.94."""
    if long.epochs <= short.epochs or final_epochs <= long.epochs:
        return long.psnr_db
    gain = max(0.0, (long.psnr_db - short.psnr_db) / math.log(long.epochs / short.epochs))
    return long.psnr_db + gain * min(math.log(LONG), math.log(final_epochs / long.epochs))


def search(ts, features: int, sized: Callable, fit: Callable, on_phase: Callable | None = None,
           should_stop: Callable[[], bool] | None = None, vary_features: bool = True) -> Outcome:
    """The best candidate. `features`: the configured network's latent features (kept unless
    `vary_features`).
    `sized(bits, features)` gives the network config and RateSettings (None for plain) for that
    rate and feature count (raising NeuvolError if the budget cannot hold it); `fit(cfg,
    train_settings, start, span)` runs the trainer, reporting progress as the fraction
    start + span · its own, and returns its TrainResult."""
    screen = candidates(features, vary_features)
    proxy, finalists = plan(ts, screen)
    out = Outcome(DEFAULT_BITS)
    if proxy is None:
        return out
    unit = SEARCH_SHARE / (screen + finalists * LONG)
    fitted: dict[tuple, Proxy] = {}  # (bits, features) -> its screen proxy
    start = 0.0

    def attempt(bits: float | None, feats: int, length: int = 1) -> Proxy | None | bool:
        """Fit one proxy `length` screen proxies long: its record, None when the budget cannot
        hold the candidate, False once a stop was requested."""
        nonlocal start
        if should_stop is not None and should_stop():
            return False
        try:
            cfg, rate = sized(bits, feats)
        except NeuvolError:
            return None  # the budget has no room for a grid at this rate and feature count
        if on_phase is not None:
            what = "plain 8-bit grid" if bits is None else f"{bits:g} bits per latent value"
            stage = "" if length == 1 else ", final"
            on_phase(Phase("search", f"{what}, {feats} features, grid {'x'.join(map(str, cfg.latent_res))}{stage}"))
        longer = replace(proxy, rate=rate, time_limit=proxy.time_limit * length if proxy.time_limit else None,
                         epochs=proxy.epochs * length if proxy.time_limit is None else proxy.epochs)
        result = fit(cfg, longer, start, unit * length)
        start += unit * length
        p = Proxy(bits, feats, cfg.latent_res, round(result.psnr_estimate_db, 3), round(result.seconds, 2),
                  result.epochs)
        out.proxies.append(p)
        if out.best is None or result.psnr_estimate_db > out.best[2].psnr_estimate_db:
            out.best = (cfg, rate, result)
        return p

    def decide(key: tuple) -> Outcome:
        out.bits, out.features = key
        return out

    def ranked() -> list[tuple]:
        """Each screened rate at its better feature count, best first (the first of equals)."""
        by_rate: dict = {}
        for k, p in fitted.items():
            if k[0] not in by_rate or p.psnr_db > fitted[by_rate[k[0]]].psnr_db:
                by_rate[k[0]] = k
        return sorted(by_rate.values(), key=lambda k: -fitted[k].psnr_db)

    for bits in SEARCH_BITS:
        p = attempt(bits, features)
        if p is False:
            return decide(ranked()[0]) if fitted else out
        if p is not None:
            fitted[(bits, features)] = p
    if not fitted:
        return out
    top = ranked()[0][0]
    for feats in _other_features(features, vary_features):
        p = attempt(top, feats)
        if p is False:
            break
        if p is not None:
            fitted[(top, feats)] = p
    chosen = ranked()
    left = ts.time_limit * (1 - SEARCH_SHARE) if ts.time_limit is not None else None
    best_key, best_score = chosen[0], -math.inf
    for key in sorted(chosen[:finalists], key=lambda k: SEARCH_BITS.index(k[0])):
        p = attempt(*key, length=LONG)
        if not p:
            break
        final_epochs = ts.epochs if left is None else min(ts.epochs, left * p.epochs / max(p.seconds, 1e-9))
        p.continued_db = round(continued(fitted[key], p, final_epochs), 3)
        if p.continued_db > best_score:
            best_key, best_score = key, p.continued_db
    return decide(best_key)
