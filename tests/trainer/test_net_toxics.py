"""The toxic interface: seeded numbers kept from before it, a new toxic without editing the
link, and reordering as one."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from trainer.library.net import (
    Bandwidth,
    BernoulliLoss,
    ConstantDelay,
    EdgeModel,
    GilbertElliott,
    LinkModel,
    NormalDelay,
    Reorder,
    Stage,
    Toxic,
    TraceDelay,
    TraceLoss,
    UniformJitter,
)
from trainer.library.net.channel import NewestReceiver, Transmitter

# Arrival times of 1500 packets (one every 3 ms, 240 bits) on each link, seed 42, recorded
# before delay, loss and bandwidth became toxics.
REFERENCE = Path(__file__).parent / "data" / "link_reference.npz"
LINKS = {
    "constant": LinkModel(ConstantDelay(7.0)),
    "normal-bernoulli": LinkModel(NormalDelay(40, 28.3), BernoulliLoss(0.05)),
    "uniform-gilbert": LinkModel(UniformJitter(20, 10), GilbertElliott(0.05, 0.3, 0.01, 0.9)),
    "bandwidth": LinkModel(NormalDelay(5, 3), BernoulliLoss(0.02), Bandwidth(60000.0, 3)),
    "trace-replay": LinkModel(TraceDelay((1.0, 5.0, 2.5, 9.0)), TraceLoss((False, True, False))),
    "trace-empirical": LinkModel(TraceDelay((1.0, 5.0, 2.5, 9.0), "empirical"),
                                 TraceLoss((False, True, False, False), "empirical")),
}


def arrivals(link: LinkModel, n: int = 1500, seed: int = 42) -> tuple[np.ndarray, Transmitter]:
    tx = Transmitter(link, np.random.SeedSequence(seed))
    t = [tx.send(i * 3.0, 240.0) for i in range(n)]
    return np.array([np.nan if x is None else x for x in t]), tx


@pytest.mark.parametrize("name", list(LINKS))
def test_links_give_the_recorded_numbers_for_a_seed(name: str) -> None:
    expected = np.load(REFERENCE)
    got, tx = arrivals(LINKS[name])
    np.testing.assert_array_equal(got, expected[name])
    assert [tx.sent, tx.lost, tx.queue_drops] == expected[f"{name}/counts"].tolist()


def test_every_model_is_a_toxic_and_a_link_lists_them_in_order() -> None:
    link = LINKS["bandwidth"]
    assert [type(t).__name__ for t in link.toxics] == ["Bandwidth", "BernoulliLoss",
                                                      "NormalDelay"]
    assert all(isinstance(t, Toxic) for t in link.toxics)
    assert all(isinstance(s, Stage) for s in link.start(np.random.SeedSequence(0)))


@dataclass(frozen=True)
class EveryOther:
    """A toxic defined outside the library: drops every second packet, adds ``ms``."""

    ms: float = 1.0

    def start(self, rng: np.random.Generator) -> Stage:
        toxic = self

        class _Stage:
            n = 0

            def __call__(self, t_ms: float, bits: float) -> float | None:
                self.n += 1
                return None if self.n % 2 == 0 else t_ms + toxic.ms

            def clear(self) -> None:
                self.n = 0

        return _Stage()


def test_a_new_toxic_composes_without_touching_the_link() -> None:
    link = LinkModel(ConstantDelay(10.0), extra=[EveryOther(2.5)])
    got, tx = arrivals(link, n=6)
    assert got[::2].tolist() == [12.5, 18.5, 24.5] and np.isnan(got[1::2]).all()
    assert (tx.lost, tx.queue_drops) == (3, 0)  # a drop that is not the queue's is a loss
    with pytest.raises(ValueError, match=r"LinkModel.extra\[0\]=.*is not a toxic"):
        LinkModel(extra=("reorder",))  # type: ignore[arg-type]


def test_an_extra_toxic_leaves_the_other_streams_as_they_were() -> None:
    base = LINKS["normal-bernoulli"]
    plain, _ = arrivals(base)
    held, _ = arrivals(LinkModel(base.delay, base.loss, extra=(Reorder(0.2, 30.0),)))
    same = np.isnan(plain) | np.isclose(held - plain, 0.0)
    later = np.isclose(held - plain, 30.0)
    assert np.array_equal(np.isnan(plain), np.isnan(held))  # the same packets are lost
    assert (same | later).all() and 0.15 < later.mean() < 0.25


def test_reorder_holds_packets_back_and_the_receiver_counts_them_stale() -> None:
    assert arrivals(LinkModel(extra=(Reorder(1.0, 7.0),)), n=3)[0].tolist() == [7.0, 10.0, 13.0]
    assert arrivals(LinkModel(extra=(Reorder(0.0, 7.0),)), n=3)[0].tolist() == [0.0, 3.0, 6.0]
    # packets 10 ms apart, a quarter held 25 ms: each held one is overtaken and arrives stale
    tx = Transmitter(LinkModel(ConstantDelay(5.0), extra=(Reorder(0.25, 25.0),)),
                     np.random.SeedSequence(1))
    rx = NewestReceiver()
    for seq in range(400):
        rx.push(tx.send(seq * 10.0), seq, seq * 10.0, seq)
        rx.poll(seq * 10.0)
    rx.poll(1e9)
    assert rx.stale + rx.delivered == 400 and 70 < rx.stale < 130


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"p": 1.5, "hold_ms": 1.0}, r"Reorder.p=1.5 is outside the allowed range \[0, 1\]"),
    ({"p": 0.1, "hold_ms": -1.0}, r"Reorder.hold_ms=-1.0 is outside the allowed range"),
])
def test_reorder_rejects_bad_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Reorder(**kwargs)


def test_an_edge_with_reordering_runs_behind_the_virtual_clock() -> None:
    import gymnasium as gym

    from trainer.lab.calf.virtual_clock import virtual_clock

    link = LinkModel(NormalDelay(20.0, 5.0), extra=(Reorder(0.3, 60.0),))
    env = virtual_clock(gym.make("CartPole-v1"), EdgeModel.symmetric(link), seed=0)
    env.reset(seed=0)
    stale, last = 0, 0
    for k in range(300):
        _, _, term, trunc, info = env.step(k % 2)
        last = info["calf"]["obs_stale"]
        if term or trunc:
            stale, last = stale + last, 0
            env.reset()
    assert stale + last > 10
