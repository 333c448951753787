"""Network models: sampled statistics, burst loss, bandwidth queue, validation, presets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from trainer.library.net import (
    Bandwidth,
    BernoulliLoss,
    ConstantDelay,
    EdgeModel,
    GilbertElliott,
    LinkModel,
    NoLoss,
    NormalDelay,
    UniformJitter,
    preset,
    regime,
)
from trainer.library.net.channel import NewestReceiver, Transmitter

N = 50_000


def draw(model, n: int = N, seed: int = 0) -> np.ndarray:
    sample = model.sampler(np.random.default_rng(seed))
    return np.array([sample() for _ in range(n)])


def test_constant_delay_is_constant() -> None:
    assert set(draw(ConstantDelay(7.5), 100)) == {7.5}
    assert ConstantDelay().mean_ms == 0.0


@pytest.mark.parametrize("mean,std", [(30.0, 10.0), (80.0, 40.0), (0.0, 40.0)])
def test_normal_delay_matches_clipped_normal(mean: float, std: float) -> None:
    model = NormalDelay(mean, std)
    x = draw(model)
    assert x.min() >= 0.0
    # The clip puts an atom at 0; its mass is binomial.
    zeros = np.mean(x == 0.0)
    p0 = model.zero_mass
    assert abs(zeros - p0) < 5 * math.sqrt(p0 * (1 - p0) / N) + 1e-9
    # The positive part is a normal truncated at 0.
    pos = x[x > 0]
    a = (0.0 - mean) / std
    ks = stats.kstest(pos, stats.truncnorm(a, np.inf, loc=mean, scale=std).cdf)
    assert ks.pvalue > 0.01
    assert x.mean() == pytest.approx(model.clipped_mean_ms, abs=5 * std / math.sqrt(N))
    assert x.std() == pytest.approx(model.clipped_std_ms, rel=0.03)


def test_uniform_jitter_matches_uniform() -> None:
    model = UniformJitter(20.0, 5.0)
    x = draw(model)
    assert x.min() >= 15.0 and x.max() <= 25.0
    assert stats.kstest(x, stats.uniform(loc=15.0, scale=10.0).cdf).pvalue > 0.01
    assert x.mean() == pytest.approx(model.mean_ms, abs=0.05)
    assert x.std() == pytest.approx(model.std_ms, rel=0.02)


@pytest.mark.parametrize("p", [0.0, 0.02, 0.1, 1.0])
def test_bernoulli_loss_rate(p: float) -> None:
    rate = draw(BernoulliLoss(p)).mean()
    assert abs(rate - p) <= 5 * math.sqrt(p * (1 - p) / N)


def test_no_loss() -> None:
    assert not draw(NoLoss(), 100).any()


def _runs(flags: np.ndarray) -> list[int]:
    """Lengths of consecutive-True runs."""
    runs, n = [], 0
    for f in flags:
        if f:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs + ([n] if n else [])


def test_gilbert_elliott_stationary_loss_and_bursts() -> None:
    model = GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25)
    assert model.stationary_bad == pytest.approx(0.05 / 0.30)
    assert model.loss_rate == pytest.approx(1 / 6)
    x = draw(model, 200_000)
    assert x.mean() == pytest.approx(model.loss_rate, abs=0.01)
    # With loss_bad=1, loss_good=0 the loss runs are the bad-state sojourns: geometric.
    assert np.mean(_runs(x)) == pytest.approx(model.mean_bad_run, rel=0.05)
    # Bursty: P(loss | previous loss) is far above the marginal rate.
    cond = x[1:][x[:-1]].mean()
    assert cond == pytest.approx(1 - model.p_bad_to_good, abs=0.02)


def test_gilbert_elliott_partial_losses() -> None:
    model = GilbertElliott(0.1, 0.3, loss_good=0.01, loss_bad=0.5)
    expected = 0.75 * 0.01 + 0.25 * 0.5
    assert model.loss_rate == pytest.approx(expected)
    assert draw(model, 200_000).mean() == pytest.approx(expected, abs=0.01)


def test_bandwidth_queue_serialises_and_drops() -> None:
    q = Bandwidth(rate_bps=8000.0, queue_packets=3).queue()  # 80 bits -> 10 ms
    assert [q.admit(0.0, 80) for _ in range(5)] == [10.0, 20.0, 30.0, None, None]
    assert q.drops == 2
    assert q.admit(10.0, 80) == 40.0  # the first packet has left, one slot is free
    assert q.admit(100.0, 80) == 110.0  # an idle link starts at once
    assert len(q) == 1


def test_transmitter_counts_queue_drops_and_loss() -> None:
    link = LinkModel(ConstantDelay(5.0), BernoulliLoss(1.0), Bandwidth(8000.0, 1))
    tx = Transmitter(link, np.random.SeedSequence(0))
    assert tx.send(0.0, 80) is None  # admitted, then lost
    assert tx.send(1.0, 80) is None  # queue full
    assert (tx.sent, tx.lost, tx.queue_drops) == (2, 1, 1)
    link = LinkModel(ConstantDelay(5.0), bandwidth=Bandwidth(8000.0))
    tx = Transmitter(link, np.random.SeedSequence(0))
    assert tx.send(0.0, 80) == 15.0  # 10 ms on the wire + 5 ms propagation


def test_newest_receiver_drops_stale_arrivals() -> None:
    rx = NewestReceiver()
    rx.reset("init", 0, 0.0)
    rx.push(30.0, 1, 0.0, "a")
    rx.push(10.0, 2, 5.0, "b")
    assert not rx.poll(5.0) and rx.latest == "init"
    assert rx.poll(10.0) and rx.latest == "b" and rx.latest_sent_ms == 5.0
    assert not rx.poll(30.0) and rx.latest == "b"
    assert rx.stale == 1 and rx.in_flight == 0


def test_same_seed_same_samples() -> None:
    for model in (NormalDelay(30, 10), UniformJitter(5, 5), BernoulliLoss(0.3),
                  GilbertElliott(0.1, 0.2)):
        assert np.array_equal(draw(model, 3000, seed=4), draw(model, 3000, seed=4))
        assert not np.array_equal(draw(model, 3000, seed=4), draw(model, 3000, seed=5))


@pytest.mark.parametrize(
    "make,field,value",
    [
        (lambda: ConstantDelay(-1.0), "ConstantDelay.ms", "-1.0"),
        (lambda: NormalDelay(-5.0, 1.0), "NormalDelay.mean_ms", "-5.0"),
        (lambda: NormalDelay(5.0, -1.0), "NormalDelay.std_ms", "-1.0"),
        (lambda: UniformJitter(2.0, 3.0), "UniformJitter.jitter_ms", "3.0"),
        (lambda: BernoulliLoss(1.5), "BernoulliLoss.p", "1.5"),
        (lambda: BernoulliLoss(-0.1), "BernoulliLoss.p", "-0.1"),
        (lambda: GilbertElliott(0.1, 2.0), "GilbertElliott.p_bad_to_good", "2.0"),
        (lambda: GilbertElliott(0.1, 0.1, loss_bad=float("nan")), "GilbertElliott.loss_bad", "nan"),
        (lambda: Bandwidth(0.0), "Bandwidth.rate_bps", "0.0"),
        (lambda: Bandwidth(-1e6), "Bandwidth.rate_bps", "-1000000.0"),
        (lambda: Bandwidth(1e6, 0), "Bandwidth.queue_packets", "0"),
    ],
)
def test_validation_names_field_value_and_range(make, field: str, value: str) -> None:
    with pytest.raises(ValueError) as err:
        make()
    msg = str(err.value)
    assert field in msg and value in msg and "allowed range" in msg


def test_link_rejects_non_models() -> None:
    with pytest.raises(ValueError, match="LinkModel.delay"):
        LinkModel(delay=0.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="LinkModel.loss"):
        LinkModel(loss=0.1)  # type: ignore[arg-type]


def _round_trip_figures(edge: EdgeModel) -> tuple[float, float, float]:
    """Mean, std (of the unclipped delays) and loss of uplink followed by downlink."""
    up, down = edge.uplink, edge.downlink
    mean = up.delay.mean_ms + down.delay.mean_ms
    std = math.hypot(up.delay.std_ms, down.delay.std_ms)
    loss = 1 - (1 - up.loss.loss_rate) * (1 - down.loss.loss_rate)
    return mean, std, loss


def test_presets_describe_the_thesis_round_trip() -> None:
    for name, (mean, std, loss) in {
        "ethernet-clean": (2.0, 0.5, 0.0),
        "wifi-normal": (30.0, 10.0, 0.02),
        "Wi-Fi-degraded": (80.0, 40.0, 0.10),
    }.items():
        edge = preset(name)
        assert isinstance(edge, EdgeModel)
        assert edge.uplink == edge.downlink
        assert _round_trip_figures(edge) == pytest.approx((mean, std, loss))
    link = preset("wifi-degraded").uplink
    assert (link.delay.mean_ms, link.delay.std_ms) == pytest.approx((40.0, 40 / math.sqrt(2)))
    assert link.loss.loss_rate == pytest.approx(1 - math.sqrt(0.9))


def test_round_trip_constructor_splits_evenly_and_validates() -> None:
    edge = EdgeModel.round_trip(50.0)
    assert edge.uplink.delay == ConstantDelay(25.0) and isinstance(edge.uplink.loss, NoLoss)
    assert EdgeModel.round_trip(0.0, 0.0, 1.0).uplink.loss.loss_rate == pytest.approx(1.0)
    with pytest.raises(ValueError, match="round_trip.loss"):
        EdgeModel.round_trip(10.0, 1.0, 1.5)
    with pytest.raises(ValueError, match="round_trip.mean_ms"):
        EdgeModel.round_trip(-1.0)


def test_wifi_degraded_decision_sees_the_stated_latency_and_loss() -> None:
    edge = preset("wifi-degraded")
    rng = np.random.default_rng(0)
    n = 60_000
    delays = [edge.uplink.delay.sampler(rng), edge.downlink.delay.sampler(rng)]
    losses = [edge.uplink.loss.sampler(rng), edge.downlink.loss.sampler(rng)]
    rtt = np.array([delays[0]() + delays[1]() for _ in range(n)])
    lost = np.array([losses[0]() | losses[1]() for _ in range(n)])
    # The clip at 0 (8% of draws per direction) lifts the mean a little above 80 ms.
    assert 80.0 <= rtt.mean() <= 84.0 and 35.0 <= rtt.std() <= 40.0
    assert abs(np.median(rtt) - 80.0) < 2.0
    assert lost.mean() == pytest.approx(0.10, abs=0.006)


def test_unknown_preset_lists_known_names() -> None:
    with pytest.raises(ValueError) as err:
        preset("dial-up")
    assert "dial-up" in str(err.value)
    for name in ("ethernet-clean", "wifi-normal", "wifi-degraded"):
        assert name in str(err.value)
    with pytest.raises(ValueError, match="stochastic"):
        regime("nope")


def test_regimes_match_chapter_8() -> None:
    def summary(name: str) -> tuple[float, float, float]:
        return _round_trip_figures(regime(name))

    assert summary("baseline") == (0.0, 0.0, 0.0)
    assert summary("delay-only") == (50.0, 0.0, 0.0)
    assert summary("latency-only") == (50.0, 0.0, 0.0)
    assert summary("full") == pytest.approx((30.0, 10.0, 0.02))
    assert summary("stochastic") == pytest.approx((0.0, 40.0, 0.0))
    assert summary("loss-only") == pytest.approx((0.0, 0.0, 0.10))
    assert regime("delay-only").uplink.delay == ConstantDelay(25.0)
