"""Network link models: each effect on a packet (delay, loss, a bandwidth queue, ...) is a toxic.

Units: times in milliseconds (float), sizes in bits, rates in bits per second.

The interface, after toxiproxy's "toxics": a ``Toxic`` is an immutable, validated
configuration of one effect; ``toxic.start(rng)`` returns its ``Stage``, the runtime state
(a Gilbert-Elliott chain's current state, a queue's backlog, a block of pre-drawn random
numbers) that decides, packet by packet, ``stage(t_ms, bits)``: the time the packet leaves the
stage, or None if the stage drops it. A link runs its stages in order, each on the time the
one before produced, so one configuration can be shared by many environments and each gets
its own, seeded, state. A new effect (reordering: ``trainer.library.net.reorder``) is a new toxic,
not an edit of the link.

The effects here: delay models (``ConstantDelay``, ``NormalDelay``, ``UniformJitter``; trace
replay in ``trainer.library.net.trace``), loss models (``NoLoss``, ``BernoulliLoss``,
``GilbertElliott``) and ``Bandwidth`` (a bounded FIFO transmit queue plus serialisation delay).

Composition: a ``LinkModel`` is one direction of a connection: an optional ``Bandwidth``,
then a loss model, then a delay model for propagation, then any ``extra`` toxics in order. A
packet that finds the queue full is dropped and counted as a queue drop; a packet that passes
the queue is then lost with the loss model's probability; survivors arrive at
``departure + delay``. An ``EdgeModel`` pairs two links, one per direction: ``uplink``
carries observations from the edge device (environment side) to the desktop (policy side);
``downlink`` carries actions back. ``EdgeModel.round_trip`` builds an edge from end-to-end
(round-trip) figures, the way thesis chapter 8 states its presets.

Reordering rule: delays are drawn independently per packet, so a later packet can overtake an
earlier one. Receivers keep only the newest: the item used is the one with the highest
sequence number that has arrived; an arrival whose sequence number is older than the newest
already delivered is stale, dropped and counted (see ``trainer.library.net.channel``).

Validation: a negative delay, a probability outside [0, 1] or a bandwidth <= 0 raises
``ValueError`` naming the field, the value and the allowed range.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

# Random numbers are drawn in blocks: one numpy call per block instead of one per packet.
BLOCK_SIZE = 1024


def check_range(
    name: str, value: float, low: float, high: float = math.inf, *, low_open: bool = False
) -> float:
    """Return ``value`` as a float if it lies in the range, else raise a ValueError naming it."""
    left = "(" if low_open else "["
    right = "]" if math.isfinite(high) else ")"
    allowed = f"{left}{low:g}, {high:g}{right}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is not a number; allowed range {allowed}") from None
    below = v <= low if low_open else v < low
    if math.isnan(v) or below or v > high or (v == high and not math.isfinite(high)):
        raise ValueError(f"{name}={value!r} is outside the allowed range {allowed}")
    return v


def block_sampler(draw: Callable[[], list]) -> Callable:
    """Turn ``draw`` (returns a list of values) into a zero-argument sampler over its blocks."""
    buf: list = []

    def sample():
        nonlocal buf
        if not buf:
            buf = draw()
            buf.reverse()  # pop() from the end keeps the drawn order
        return buf.pop()

    return sample


# ------------------------------------------------------------------------ the toxic interface


@runtime_checkable
class Stage(Protocol):
    """The runtime state of one toxic on one link."""

    def __call__(self, t_ms: float, bits: float) -> float | None:
        """A packet reaches the stage at ``t_ms``: when it leaves it, or None if dropped."""
        ...

    def clear(self) -> None:
        """Forget time-dependent state (the clock is about to restart); streams continue."""
        ...


@runtime_checkable
class Toxic(Protocol):
    """One effect on a link's packets (delay, loss, a queue, reordering ...)."""

    def start(self, rng: np.random.Generator) -> Stage:
        """A fresh stage drawing its randomness from ``rng``."""
        ...


class _DelayStage:
    __slots__ = ("_draw",)

    def __init__(self, draw: Callable[[], float]) -> None:
        self._draw = draw

    def __call__(self, t_ms: float, bits: float) -> float | None:
        return t_ms + self._draw()

    def clear(self) -> None:
        pass


class _LossStage:
    __slots__ = ("_lost",)

    def __init__(self, lost: Callable[[], bool]) -> None:
        self._lost = lost

    def __call__(self, t_ms: float, bits: float) -> float | None:
        return None if self._lost() else t_ms

    def clear(self) -> None:
        pass


class DelayToxic:
    """Base of delay models: the toxic adds one ``sampler`` draw to every packet's time."""

    def start(self, rng: np.random.Generator) -> Stage:
        return _DelayStage(self.sampler(rng))  # type: ignore[attr-defined]


class LossToxic:
    """Base of loss models: the toxic drops the packets its ``sampler`` says are lost."""

    def start(self, rng: np.random.Generator) -> Stage:
        return _LossStage(self.sampler(rng))  # type: ignore[attr-defined]


# ----------------------------------------------------------------------------- delay models


@runtime_checkable
class DelayModel(Toxic, Protocol):
    """One-way propagation delay of a packet, in milliseconds.

    ``mean_ms`` and ``std_ms`` are the model's nominal parameters (for ``NormalDelay``, those
    of the normal before the clip at 0; its ``clipped_*`` properties give the sample moments).
    """

    @property
    def mean_ms(self) -> float: ...

    @property
    def std_ms(self) -> float: ...

    def sampler(self, rng: np.random.Generator) -> Callable[[], float]:
        """Return a callable drawing one delay (ms) per call from ``rng``."""
        ...


@dataclass(frozen=True)
class ConstantDelay(DelayToxic):
    """Every packet is delayed by exactly ``ms``."""

    ms: float = 0.0

    def __post_init__(self) -> None:
        check_range("ConstantDelay.ms", self.ms, 0.0)

    @property
    def mean_ms(self) -> float:
        return float(self.ms)

    @property
    def std_ms(self) -> float:
        return 0.0

    def sampler(self, rng: np.random.Generator) -> Callable[[], float]:
        ms = float(self.ms)
        return lambda: ms


@dataclass(frozen=True)
class NormalDelay(DelayToxic):
    """Delay ~ max(0, N(mean_ms, std_ms^2)): the thesis's jittery-link model."""

    mean_ms: float
    std_ms: float

    def __post_init__(self) -> None:
        check_range("NormalDelay.mean_ms", self.mean_ms, 0.0)
        check_range("NormalDelay.std_ms", self.std_ms, 0.0)

    @property
    def zero_mass(self) -> float:
        """Probability that the clip at 0 applies (an atom at zero delay)."""
        if self.std_ms == 0:
            return 1.0 if self.mean_ms == 0 else 0.0
        return _phi_cdf(-self.mean_ms / self.std_ms)

    @property
    def clipped_mean_ms(self) -> float:
        """Mean of the clipped distribution (what the samples average to)."""
        return self._clipped_moments()[0]

    @property
    def clipped_std_ms(self) -> float:
        """Standard deviation of the clipped distribution."""
        m1, m2 = self._clipped_moments()
        return math.sqrt(max(0.0, m2 - m1 * m1))

    def _clipped_moments(self) -> tuple[float, float]:
        mu, s = float(self.mean_ms), float(self.std_ms)
        if s == 0:
            return mu, mu * mu
        a = mu / s
        cdf, pdf = _phi_cdf(a), math.exp(-0.5 * a * a) / math.sqrt(2 * math.pi)
        return mu * cdf + s * pdf, (mu * mu + s * s) * cdf + mu * s * pdf

    def sampler(self, rng: np.random.Generator) -> Callable[[], float]:
        mu, s = float(self.mean_ms), float(self.std_ms)
        return block_sampler(
            lambda: np.maximum(0.0, mu + s * rng.standard_normal(BLOCK_SIZE)).tolist()
        )


@dataclass(frozen=True)
class UniformJitter(DelayToxic):
    """Delay ~ U[base_ms - jitter_ms, base_ms + jitter_ms]; needs jitter_ms <= base_ms."""

    base_ms: float
    jitter_ms: float

    def __post_init__(self) -> None:
        base = check_range("UniformJitter.base_ms", self.base_ms, 0.0)
        check_range("UniformJitter.jitter_ms", self.jitter_ms, 0.0, base)

    @property
    def mean_ms(self) -> float:
        return float(self.base_ms)

    @property
    def std_ms(self) -> float:
        return 2 * float(self.jitter_ms) / math.sqrt(12)

    def sampler(self, rng: np.random.Generator) -> Callable[[], float]:
        lo, width = self.base_ms - self.jitter_ms, 2.0 * self.jitter_ms
        return block_sampler(lambda: (lo + width * rng.random(BLOCK_SIZE)).tolist())


def _phi_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


# ------------------------------------------------------------------------------ loss models


@runtime_checkable
class LossModel(Toxic, Protocol):
    """Whether each packet is lost in transit."""

    @property
    def loss_rate(self) -> float:
        """Long-run fraction of packets lost."""
        ...

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:
        """Return a callable that says, once per packet in order, whether it is lost."""
        ...


@dataclass(frozen=True)
class NoLoss(LossToxic):
    """Nothing is lost."""

    @property
    def loss_rate(self) -> float:
        return 0.0

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:
        return lambda: False


@dataclass(frozen=True)
class BernoulliLoss(LossToxic):
    """Each packet is lost independently with probability ``p``."""

    p: float

    def __post_init__(self) -> None:
        check_range("BernoulliLoss.p", self.p, 0.0, 1.0)

    @property
    def loss_rate(self) -> float:
        return float(self.p)

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:
        p = float(self.p)
        if p == 0.0:
            return lambda: False
        return block_sampler(lambda: (rng.random(BLOCK_SIZE) < p).tolist())


@dataclass(frozen=True)
class GilbertElliott(LossToxic):
    """Burst loss: a two-state (good/bad) Markov chain, each state with its own loss probability.

    Per packet: the packet is lost with the current state's probability, then the chain moves
    (good -> bad with ``p_good_to_bad``, bad -> good with ``p_bad_to_good``). The chain starts
    in a state drawn from its stationary distribution, so loss rates are unbiased from the
    first packet.
    """

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            check_range(f"GilbertElliott.{name}", getattr(self, name), 0.0, 1.0)

    @property
    def stationary_bad(self) -> float:
        """Stationary probability of the bad state (0 when the chain never leaves good)."""
        total = self.p_good_to_bad + self.p_bad_to_good
        return 0.0 if total == 0 else self.p_good_to_bad / total

    @property
    def loss_rate(self) -> float:
        pb = self.stationary_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad

    @property
    def mean_bad_run(self) -> float:
        """Mean number of consecutive packets spent in the bad state (inf if absorbing)."""
        return math.inf if self.p_bad_to_good == 0 else 1.0 / self.p_bad_to_good

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:
        uniform = block_sampler(lambda: rng.random(BLOCK_SIZE).tolist())
        g2b, b2g = float(self.p_good_to_bad), float(self.p_bad_to_good)
        lg, lb = float(self.loss_good), float(self.loss_bad)
        bad = uniform() < self.stationary_bad

        def lost() -> bool:
            nonlocal bad
            if bad:
                out = uniform() < lb
                bad = not uniform() < b2g
            else:
                out = uniform() < lg
                bad = uniform() < g2b
            return out

        return lost


# -------------------------------------------------------------------------------- bandwidth


@dataclass(frozen=True)
class Bandwidth:
    """A link rate with a bounded FIFO transmit queue.

    ``queue_packets`` counts packets in the system (waiting plus the one being sent). A packet
    takes ``bits / rate_bps`` seconds to serialise once it reaches the head of the queue.
    """

    rate_bps: float
    queue_packets: int = 1000

    def __post_init__(self) -> None:
        check_range("Bandwidth.rate_bps", self.rate_bps, 0.0, low_open=True)
        check_range("Bandwidth.queue_packets", self.queue_packets, 1.0)
        if int(self.queue_packets) != self.queue_packets:
            raise ValueError(
                f"Bandwidth.queue_packets={self.queue_packets!r} is not an integer >= 1"
            )

    def serialisation_ms(self, bits: float) -> float:
        """Time to put ``bits`` on the wire, in milliseconds."""
        return 1000.0 * bits / self.rate_bps

    def queue(self) -> TransmitQueue:
        """Return a fresh, empty queue for one link."""
        return TransmitQueue(self)

    def start(self, rng: np.random.Generator) -> TransmitQueue:
        """The toxic's stage: a fresh queue (a queue draws no random numbers)."""
        return TransmitQueue(self)


class TransmitQueue:
    """Runtime state of a ``Bandwidth``: departure times of the packets still in the system."""

    __slots__ = ("_ms_per_bit", "_capacity", "_departures", "drops")

    def __init__(self, bandwidth: Bandwidth) -> None:
        self._ms_per_bit = 1000.0 / bandwidth.rate_bps
        self._capacity = int(bandwidth.queue_packets)
        self._departures: deque[float] = deque()
        self.drops = 0

    def admit(self, t_ms: float, bits: float) -> float | None:
        """Enqueue a packet offered at ``t_ms``; its departure time, or None if dropped."""
        deps = self._departures
        while deps and deps[0] <= t_ms:
            deps.popleft()
        if len(deps) >= self._capacity:
            self.drops += 1
            return None
        start = deps[-1] if deps else t_ms
        departure = start + bits * self._ms_per_bit
        deps.append(departure)
        return departure

    __call__ = admit

    def clear(self) -> None:
        """Forget the backlog (the clock is about to restart); drop counts are kept."""
        self._departures.clear()

    def __len__(self) -> int:
        return len(self._departures)


# ------------------------------------------------------------------------------ composition


@dataclass(frozen=True)
class LinkModel:
    """One direction of a connection: optional bandwidth queue, then loss, then delay, then
    the ``extra`` toxics in order (e.g. ``trainer.library.net.reorder.Reorder``)."""

    delay: DelayModel = field(default_factory=ConstantDelay)
    loss: LossModel = field(default_factory=NoLoss)
    bandwidth: Bandwidth | None = None
    extra: tuple[Toxic, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.delay, DelayModel):
            raise ValueError(f"LinkModel.delay={self.delay!r} is not a delay model")
        if not isinstance(self.loss, LossModel):
            raise ValueError(f"LinkModel.loss={self.loss!r} is not a loss model")
        if self.bandwidth is not None and not isinstance(self.bandwidth, Bandwidth):
            raise ValueError(f"LinkModel.bandwidth={self.bandwidth!r} is not a Bandwidth")
        object.__setattr__(self, "extra", tuple(self.extra))
        for i, toxic in enumerate(self.extra):
            if not isinstance(toxic, Toxic):
                raise ValueError(f"LinkModel.extra[{i}]={toxic!r} is not a toxic (has no start)")

    @property
    def toxics(self) -> tuple[Toxic, ...]:
        """The link's toxics in the order a packet meets them."""
        first: tuple[Toxic, ...] = (self.bandwidth,) if self.bandwidth is not None else ()
        return (*first, self.loss, self.delay, *self.extra)

    def start(self, seed: np.random.SeedSequence) -> list[Stage]:
        """Fresh stages in ``toxics`` order, each with its own generator from ``seed``.

        Child seeds go by role (delay, loss, bandwidth, then the extras in order), so adding
        a toxic leaves the streams of the others as they were.
        """
        delay_seed, loss_seed, queue_seed, *extra_seeds = seed.spawn(3 + len(self.extra))
        stages = []
        if self.bandwidth is not None:
            stages.append(self.bandwidth.start(np.random.default_rng(queue_seed)))
        stages.append(self.loss.start(np.random.default_rng(loss_seed)))
        stages.append(self.delay.start(np.random.default_rng(delay_seed)))
        stages.extend(t.start(np.random.default_rng(s))
                      for t, s in zip(self.extra, extra_seeds, strict=True))
        return stages


@dataclass(frozen=True)
class EdgeModel:
    """Both directions of one graph edge: ``uplink`` (observations) and ``downlink`` (actions)."""

    uplink: LinkModel = field(default_factory=LinkModel)
    downlink: LinkModel = field(default_factory=LinkModel)

    @classmethod
    def symmetric(cls, link: LinkModel) -> EdgeModel:
        """The same model, independently sampled, in both directions."""
        return cls(uplink=link, downlink=link)

    @classmethod
    def round_trip(cls, mean_ms: float, std_ms: float = 0.0, loss: float = 0.0,
                   bandwidth: Bandwidth | None = None) -> EdgeModel:
        """An edge whose round trip (uplink then downlink) has the given figures.

        The round trip is split evenly into two independent directions: each has delay
        max(0, N(mean_ms / 2, (std_ms / sqrt 2)^2)) (a constant ``mean_ms / 2`` when
        ``std_ms`` is 0) and Bernoulli loss ``1 - sqrt(1 - loss)``, so the sum of the two
        unclipped delays has mean ``mean_ms`` and standard deviation ``std_ms``, and a
        decision's observation or action is lost with probability ``loss``. ``bandwidth``
        applies to each direction.
        """
        check_range("EdgeModel.round_trip.mean_ms", mean_ms, 0.0)
        check_range("EdgeModel.round_trip.std_ms", std_ms, 0.0)
        check_range("EdgeModel.round_trip.loss", loss, 0.0, 1.0)
        delay: DelayModel = (NormalDelay(mean_ms / 2, std_ms / math.sqrt(2)) if std_ms > 0
                             else ConstantDelay(mean_ms / 2))
        p_dir = 1.0 - math.sqrt(1.0 - loss)
        link_loss: LossModel = BernoulliLoss(p_dir) if loss > 0 else NoLoss()
        return cls.symmetric(LinkModel(delay, link_loss, bandwidth))
