"""The rate–distortion search's control flow (core/pipeline/rd_search.py) with a scripted trainer: which
candidates it fits, in which order, how the finals choose, what it keeps when one does not fit
the budget or a stop comes. test_latent_rate.py runs it end to end on a real volume."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import pytest

from neuvol.core.pipeline import rd_search
from neuvol.core.model.config import NetworkConfig
from neuvol.core.errors import NeuvolError
from neuvol.core.pipeline.rd_search import (DEFAULT_BITS, FEATURE_CHOICES, FINALISTS, LONG, SEARCH_BITS, SEARCH_SHARE, Proxy,
                                   continued, search)
from neuvol.core.train.settings import TrainSettings


@dataclass
class Fitted:
    psnr_estimate_db: float
    seconds: float
    epochs: int


class Script:
    """sized/fit pair: `scores[(bits, features)]` is the PSNR a screen proxy ends at, `long[...]`
    the PSNR its finalist's fit ends at (the screen's if absent); a fit runs 10 epochs per second
    of its time limit (or its epochs); `missing` do not fit the budget."""

    def __init__(self, scores: dict, missing=(), stop_after: int | None = None, long: dict | None = None):
        self.scores, self.missing, self.stop_after, self.long = scores, set(missing), stop_after, long or {}
        self.fitted: list[tuple] = []
        self.lengths: list[float] = []
        self.spans: list[tuple[float, float]] = []

    def sized(self, bits, features):
        if (bits, features) in self.missing:
            raise NeuvolError("no room")
        return replace(NetworkConfig(), latent_features=features), ("rate", bits, features)

    def fit(self, cfg, ts, start, span):
        key = ts.rate[1:]
        length = ts.time_limit if ts.time_limit is not None else ts.epochs
        final = bool(self.lengths) and length > min(self.lengths)
        self.fitted.append(key)
        self.lengths.append(length)
        self.spans.append((start, span))
        psnr = self.long.get(key, self.scores[key]) if final else self.scores[key]
        seconds = ts.time_limit if ts.time_limit is not None else ts.epochs / 10
        return Fitted(psnr, seconds, int(round(10 * seconds)))

    def should_stop(self) -> bool:
        return self.stop_after is not None and len(self.fitted) >= self.stop_after


def scores(first: dict, second: dict | None = None) -> dict:
    out = {(b, 16): first.get(b, 30.0) for b in SEARCH_BITS}
    for bits in SEARCH_BITS:
        out.update({(bits, f): (second or {}).get(f, 0.0) for f in FEATURE_CHOICES if f != 16})
    return out


TS = TrainSettings(time_limit=300.0, epochs=10**9)  # as core/pipeline/compress.py sets a time-limited run


def test_every_rate_then_the_other_feature_count_at_the_best_then_the_finals():
    s = Script(scores({None: 31.0, 1.5: 33.0, 2.0: 32.0}, {32: 32.5}))
    out = search(TS, 16, s.sized, s.fit)
    screen = [(b, 16) for b in SEARCH_BITS] + [(1.5, 32)]
    # the two best rates, each at its better feature count, in SEARCH_BITS order
    assert s.fitted == screen + [(1.5, 16), (2.0, 16)]
    assert s.lengths[len(screen):] == [LONG * s.lengths[0]] * FINALISTS
    assert set(s.lengths[:len(screen)]) == {s.lengths[0]}
    assert (out.bits, out.features) == (1.5, 16)
    assert out.best[1] == ("rate", 1.5, 16)
    assert [p.continued_db is not None for p in out.proxies] == [False] * len(screen) + [True] * FINALISTS
    # the proxies share SEARCH_SHARE of the run's progress bar, back to back, by their lengths
    units = rd_search.candidates(16) + FINALISTS * LONG
    ends = [a + b for a, b in s.spans]
    assert [a for a, _ in s.spans[1:]] == pytest.approx(ends[:-1])
    assert [b for _, b in s.spans] == pytest.approx([SEARCH_SHARE / units] * len(screen)
                                                    + [LONG * SEARCH_SHARE / units] * FINALISTS)
    assert ends[-1] == pytest.approx(SEARCH_SHARE)
    # the whole search stays within its share of the time limit
    assert out.seconds == pytest.approx(SEARCH_SHARE * TS.time_limit)


def test_the_finals_choose_the_curve_that_ends_highest():
    """Heptane 1:30's shape: plain leads the screen, 3 bits gains faster and ends ahead."""
    s = Script(scores({None: 35.0, 3.0: 34.2}), long={(None, 16): 36.0, (3.0, 16): 35.8})
    out = search(TS, 16, s.sized, s.fit)
    assert s.fitted[-FINALISTS:] == [(None, 16), (3.0, 16)]
    assert out.bits == 3.0
    plain, three = out.proxies[-2:]
    assert three.continued_db > plain.continued_db
    # 50 epochs, then 150: that gain for 450 epochs (the final run has 2400 to come)
    assert three.continued_db == pytest.approx(35.8 + (35.8 - 34.2), abs=1e-3)
    assert plain.continued_db == pytest.approx(36.0 + (36.0 - 35.0), abs=1e-3)


def test_continued_carries_the_measured_gain_for_the_same_time_again_and_never_a_loss():
    short = Proxy(2.0, 16, (8, 8, 8), 30.0, 5.0, 10)
    long = replace(short, psnr_db=31.0, epochs=30)
    assert LONG == 3
    assert continued(short, long, 270) == pytest.approx(32.0)  # 30 -> 90 epochs, not to 270
    # a faster candidate's step is longer, but its span is LONG times its epochs all the same
    assert continued(short, replace(long, epochs=20), 270) == pytest.approx(31.0 + math.log(3) / math.log(2))
    assert continued(short, long, 45) == pytest.approx(31.0 + math.log(1.5) / math.log(3))  # the final run's end
    assert continued(short, replace(long, psnr_db=29.5), 270) == 29.5  # noise, not a curve
    assert continued(short, long, 20) == 31.0  # no more epochs to come


def test_a_run_too_short_for_the_finals_is_chosen_by_the_screen():
    ts = replace(TS, time_limit=150.0)  # 30 s of search: 5 s per screen proxy, 2.5 with finals
    s = Script(scores({1.0: 33.0, 2.0: 32.0}), long={(2.0, 16): 40.0})
    out = search(ts, 16, s.sized, s.fit)
    assert s.fitted == [(b, 16) for b in SEARCH_BITS] + [(1.0, 32)]
    assert out.bits == 1.0 and all(p.continued_db is None for p in out.proxies)


def test_a_wider_grid_of_features_wins_when_its_proxy_is_better():
    s = Script(scores({2.0: 33.0}, {32: 34.0}))
    out = search(TS, 16, s.sized, s.fit)
    assert (out.bits, out.features) == (2.0, 32)


def test_plain_wins_when_the_rate_term_does_not_pay():
    s = Script(scores({None: 35.0}))
    out = search(TS, 16, s.sized, s.fit)
    assert out.bits is None and out.best[1] == ("rate", None, 16)
    assert s.fitted[len(SEARCH_BITS)] == (None, 32)


@pytest.mark.parametrize("lead, chosen", [(0.0, None), (0.05, 2.0), (0.42, 2.0)])
def test_plain_wins_only_a_tie(lead, chosen):
    """0.42 dB: mni152 1:30's 2-bit lead, which a 0.5 dB margin for plain once threw away."""
    s = Script(scores({None: 35.0, 2.0: 35.0 + lead}))  # both finalists, gaining alike
    assert search(TS, 16, s.sized, s.fit).bits == chosen


def test_a_candidate_the_budget_cannot_hold_is_skipped():
    s = Script(scores({1.0: 36.0}), missing={(3.0, 16), (1.0, 32)})
    out = search(TS, 16, s.sized, s.fit)
    assert (3.0, 16) not in s.fitted and (1.0, 32) not in s.fitted
    assert out.bits == 1.0 and len(out.proxies) == len(SEARCH_BITS) - 1 + FINALISTS


def test_a_stop_keeps_the_best_proxy_so_far():
    s = Script(scores({None: 31.0, 1.0: 30.0, 1.5: 40.0}), stop_after=2)
    out = search(TS, 16, s.sized, s.fit, should_stop=s.should_stop)
    assert s.fitted == [(None, 16), (1.0, 16)]
    assert out.bits is None and out.best is not None


def test_a_stop_in_the_finals_keeps_the_best_trained_proxy():
    s = Script(scores({None: 31.0, 2.0: 33.0}), long={(None, 16): 36.0}, stop_after=rd_search.candidates(16) + 1)
    out = search(TS, 16, s.sized, s.fit, should_stop=s.should_stop)
    assert s.fitted[-1] == (None, 16)  # the first finalist, then the stop
    assert out.best[1] == ("rate", None, 16) and out.best[2].psnr_estimate_db == 36.0


@pytest.mark.parametrize("ts", [TrainSettings(time_limit=10.0), TrainSettings(epochs=20)])
def test_a_run_too_short_for_proxies_trains_the_default(ts):
    s = Script(scores({}))
    out = search(ts, 16, s.sized, s.fit)
    assert s.fitted == [] and out.bits == DEFAULT_BITS and out.features is None


def test_given_features_are_kept():
    s = Script(scores({2.0: 33.0}, {32: 40.0}))
    out = search(TS, 16, s.sized, s.fit, vary_features=False)
    assert s.fitted[:len(SEARCH_BITS)] == [(b, 16) for b in SEARCH_BITS] and out.features == 16
    assert all(f == 16 for _, f in s.fitted)


def test_a_network_without_a_grid_has_nothing_to_search():
    from neuvol.core import CompressSettings
    from neuvol.core.pipeline.compress import _choose_bits

    def fit(*_):
        raise AssertionError("no proxy should train")
    settings = CompressSettings(ratio=10, network=NetworkConfig(latent_features=0))
    assert _choose_bits(settings, Script({}).sized, 1000, fit, None, None).bits is None


def test_the_cli_keeps_explicit_latent_features(monkeypatch, tmp_path):
    from neuvol.core.cli import commands
    from neuvol.core.pipeline import compress as compress_module

    seen = {}

    def fake(volume, settings, **_):
        seen["settings"] = settings
        raise NeuvolError("stop here")
    monkeypatch.setattr(compress_module, "compress", fake)
    src = tmp_path / "v_8x8x8_uint8.raw"
    src.write_bytes(bytes(range(256)) * 2)
    for extra, searched in (([], True), (["--latent-features", "16"], False)):
        assert commands.main(["compress", str(src), "-o", str(tmp_path / "a.nvol"), "--ratio", "2", *extra]) != 0
        assert seen["settings"].search_features is searched
        assert seen["settings"].network.latent_features == 16
