"""Rate–distortion choice under a byte budget: how many coded bits per latent value to train for.

A budget can buy a coarse grid of precise values or a fine grid of cheap ones; which is better
depends on the volume (benchmarks/compression.py, "bits per value"). So before the real
training, each candidate in SEARCH_BITS gets a short proxy fit — the same trainer, grid sized
for that rate, steered to it — and the one whose proxy ends with the highest PSNR on its
training samples (measured on the rounded grid, in the last part of its schedule) trains for the
rest of the time. The proxies' time is part of the time limit, so `--time-limit` still bounds
the whole run, and their epochs are reported as progress (the bar covers the whole run). A stop
requested during the search keeps the best proxy trained so far: a complete asset at the budget.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

SEARCH_BITS = (1.0, 1.5, 2.0, 3.0)
DEFAULT_BITS = 2.0  # without a search (no size target, or too little time for proxies)
SEARCH_SHARE = 0.2  # of the time limit (or epochs) the proxies take together
MIN_PROXY_SECONDS = 4.0
MIN_PROXY_EPOCHS = 2


@dataclass
class Proxy:
    bits: float
    latent_res: tuple[int, int, int]
    psnr_db: float
    seconds: float


@dataclass
class Outcome:
    """The search's answer: the bits to train for, every proxy, and the best proxy's network
    (config, RateSettings, TrainResult), which a run stopped during the search keeps."""

    bits: float
    proxies: list[Proxy] = field(default_factory=list)
    best: tuple | None = None

    @property
    def seconds(self) -> float:
        return sum(p.seconds for p in self.proxies)


def proxy_settings(ts, candidates: int):
    """TrainSettings for one proxy, or None when the run is too short to afford them."""
    if ts.time_limit is not None:
        share = ts.time_limit * SEARCH_SHARE / candidates
        return replace(ts, time_limit=share) if share >= MIN_PROXY_SECONDS else None
    epochs = int(ts.epochs * SEARCH_SHARE / candidates)
    return replace(ts, epochs=epochs) if epochs >= MIN_PROXY_EPOCHS else None


def search(ts, sized: Callable, fit: Callable, on_phase: Callable | None = None,
           should_stop: Callable[[], bool] | None = None) -> Outcome:
    """The best of SEARCH_BITS. `sized(bits)` gives the network config and RateSettings for that
    rate (raising NeuvolError if the budget cannot hold it); `fit(cfg, train_settings, start,
    span)` runs the trainer, reporting progress as the fraction start + span · its own, and
    returns its TrainResult."""
    from .errors import NeuvolError
    from .trainer import Phase

    proxy = proxy_settings(ts, len(SEARCH_BITS))
    if proxy is None:
        return Outcome(DEFAULT_BITS)
    out = Outcome(DEFAULT_BITS)
    span = SEARCH_SHARE / len(SEARCH_BITS)
    best_psnr = float("-inf")
    for i, bits in enumerate(SEARCH_BITS):
        if should_stop is not None and should_stop():
            break
        try:
            cfg, rate = sized(bits)
        except NeuvolError:
            continue  # the budget has no room for a grid at this rate
        if on_phase is not None:
            on_phase(Phase("search", f"{bits:g} bits per latent value, grid {'x'.join(map(str, cfg.latent_res))}"))
        result = fit(cfg, replace(proxy, rate=rate), i * span, span)
        out.proxies.append(Proxy(bits, cfg.latent_res, round(result.psnr_estimate_db, 3), round(result.seconds, 2)))
        if out.best is None or result.psnr_estimate_db > best_psnr:
            best_psnr, out.bits, out.best = result.psnr_estimate_db, bits, (cfg, rate, result)
    return out
