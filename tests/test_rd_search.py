"""The rate–distortion search's control flow (core/rd_search.py) with a scripted trainer: which
candidates it fits, in which order, what it keeps when one does not fit the budget or a stop
comes. test_latent_rate.py runs it end to end on a real volume."""
from __future__ import annotations

from dataclasses import dataclass, replace

import pytest

from neuvol.core import rd_search
from neuvol.core.config import NetworkConfig
from neuvol.core.errors import NeuvolError
from neuvol.core.rd_search import DEFAULT_BITS, FEATURE_CHOICES, SEARCH_BITS, SEARCH_SHARE, search
from neuvol.core.trainer import TrainSettings


@dataclass
class Fitted:
    psnr_estimate_db: float
    seconds: float = 1.0


class Script:
    """sized/fit pair: `scores[(bits, features)]` is the PSNR a proxy ends at; `missing` do not
    fit the budget."""

    def __init__(self, scores: dict, missing=(), stop_after: int | None = None):
        self.scores, self.missing, self.stop_after = scores, set(missing), stop_after
        self.fitted: list[tuple] = []
        self.spans: list[tuple[float, float]] = []

    def sized(self, bits, features):
        if (bits, features) in self.missing:
            raise NeuvolError("no room")
        return replace(NetworkConfig(), latent_features=features), ("rate", bits, features)

    def fit(self, cfg, ts, start, span):
        key = ts.rate[1:]
        self.fitted.append(key)
        self.spans.append((start, span))
        return Fitted(self.scores[key])

    def should_stop(self) -> bool:
        return self.stop_after is not None and len(self.fitted) >= self.stop_after


def scores(first: dict, second: dict | None = None) -> dict:
    out = {(b, 16): first.get(b, 30.0) for b in SEARCH_BITS}
    for bits in SEARCH_BITS:
        out.update({(bits, f): (second or {}).get(f, 0.0) for f in FEATURE_CHOICES if f != 16})
    return out


TS = TrainSettings(time_limit=300.0)


def test_every_rate_then_the_other_feature_count_at_the_winner():
    s = Script(scores({None: 31.0, 1.5: 33.0, 2.0: 32.0}, {32: 32.5}))
    out = search(TS, 16, s.sized, s.fit)
    assert s.fitted == [(b, 16) for b in SEARCH_BITS] + [(1.5, 32)]
    assert (out.bits, out.features) == (1.5, 16)
    assert out.best[1] == ("rate", 1.5, 16)
    assert [p.bits for p in out.proxies] == list(SEARCH_BITS) + [1.5]
    # the proxies share SEARCH_SHARE of the run's progress bar, back to back
    count = rd_search.candidates(16)
    assert s.spans == [pytest.approx((i * SEARCH_SHARE / count, SEARCH_SHARE / count)) for i in range(count)]


def test_a_wider_grid_of_features_wins_when_its_proxy_is_better():
    s = Script(scores({2.0: 33.0}, {32: 34.0}))
    out = search(TS, 16, s.sized, s.fit)
    assert (out.bits, out.features) == (2.0, 32)


def test_plain_wins_when_the_rate_term_does_not_pay():
    s = Script(scores({None: 35.0}))
    out = search(TS, 16, s.sized, s.fit)
    assert out.bits is None and out.best[1] == ("rate", None, 16)
    assert s.fitted[-1] == (None, 32)


@pytest.mark.parametrize("lead, chosen", [(0.0, None), (0.05, 2.0), (0.42, 2.0)])
def test_plain_wins_only_a_tie(lead, chosen):
    """0.42 dB: mni152 1:30's 2-bit lead, which a 0.5 dB margin for plain once threw away."""
    s = Script(scores({None: 35.0, 2.0: 35.0 + lead}))
    assert search(TS, 16, s.sized, s.fit).bits == chosen


def test_a_candidate_the_budget_cannot_hold_is_skipped():
    s = Script(scores({1.0: 36.0}), missing={(3.0, 16), (1.0, 32)})
    out = search(TS, 16, s.sized, s.fit)
    assert (3.0, 16) not in s.fitted and (1.0, 32) not in s.fitted
    assert out.bits == 1.0 and len(out.proxies) == len(SEARCH_BITS) - 1


def test_a_stop_keeps_the_best_proxy_so_far():
    s = Script(scores({None: 31.0, 1.0: 30.0, 1.5: 40.0}), stop_after=2)
    out = search(TS, 16, s.sized, s.fit, should_stop=s.should_stop)
    assert s.fitted == [(None, 16), (1.0, 16)]
    assert out.bits is None and out.best is not None


@pytest.mark.parametrize("ts", [TrainSettings(time_limit=10.0), TrainSettings(epochs=20)])
def test_a_run_too_short_for_proxies_trains_the_default(ts):
    s = Script(scores({}))
    out = search(ts, 16, s.sized, s.fit)
    assert s.fitted == [] and out.bits == DEFAULT_BITS and out.features is None


def test_given_features_are_kept():
    s = Script(scores({2.0: 33.0}, {32: 40.0}))
    out = search(TS, 16, s.sized, s.fit, vary_features=False)
    assert s.fitted == [(b, 16) for b in SEARCH_BITS] and out.features == 16


def test_a_network_without_a_grid_has_nothing_to_search():
    from neuvol.core.compress import CompressSettings, _choose_bits

    def fit(*_):
        raise AssertionError("no proxy should train")
    settings = CompressSettings(ratio=10, network=NetworkConfig(latent_features=0))
    assert _choose_bits(settings, Script({}).sized, 1000, fit, None, None).bits is None


def test_the_cli_keeps_explicit_latent_features(monkeypatch, tmp_path):
    from neuvol.core import cli, compress as compress_module

    seen = {}

    def fake(volume, settings, **_):
        seen["settings"] = settings
        raise NeuvolError("stop here")
    monkeypatch.setattr(compress_module, "compress", fake)
    src = tmp_path / "v_8x8x8_uint8.raw"
    src.write_bytes(bytes(range(256)) * 2)
    for extra, searched in (([], True), (["--latent-features", "16"], False)):
        assert cli.main(["compress", str(src), "-o", str(tmp_path / "a.nvol"), "--ratio", "2", *extra]) != 0
        assert seen["settings"].search_features is searched
        assert seen["settings"].network.latent_features == 16
