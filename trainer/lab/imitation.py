"""The imitation loop every student is distilled with (pixel students,
`trainer.lab.distillation.state_distill`; the synthesis teachers, `trainer.lab.synthesis.dagger`;
the web pointing students, `trainer.lab.web_students.pointing_distill`).

Round i acts with the teacher with probability beta_i = ``beta_decay ** i`` and with the
student otherwise (DAgger, Ross et al. 2011): the student's own states join the data, labelled
with the teacher's actions, and the student is fitted to everything gathered so far. Round 0
is the teacher alone, so one round is behaviour cloning. What a round collects, how it fits and
what it reports belong to the student (`ImitationStudent`); the schedule and the order of the
three steps belong here, once.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class ImitationRound:
    """One round as it happened: its index, beta, the samples it added, the fit's losses, and
    the seconds since the round started (collection and fit, before the report)."""

    index: int
    beta: float
    samples: int
    losses: list[float]
    seconds: float


class ImitationStudent(Protocol):
    """A student's part of the loop."""

    @abstractmethod
    def collect(self, index: int, beta: float) -> int:
        """Roll out (the teacher acting with probability `beta`), label what was visited with
        the teacher's actions, add it to the data; the samples added."""

    @abstractmethod
    def fit(self, index: int) -> list[float]:
        """Fit the student to all the data gathered so far; the losses."""

    def report(self, done: ImitationRound, started: float) -> None:  # noqa: B027
        """After the round (evaluation, logs); `started` is its ``time.perf_counter()``."""


def beta(index: int, beta_decay: float) -> float:
    """The teacher's share of the actions in round `index`."""
    return beta_decay ** index


def imitate(student: ImitationStudent, rounds: int, beta_decay: float = 0.5, start: int = 0
            ) -> list[ImitationRound]:
    """Rounds `start` .. `rounds` - 1 of collect, fit, report (a resumed run starts after
    the rounds it has done); every round as it happened."""
    if rounds < 1:
        raise ValueError(f"rounds = {rounds}: must be >= 1")
    if not 0 <= start < rounds:
        raise ValueError(f"start = {start}: must be in 0..{rounds - 1}")
    if not 0 <= beta_decay <= 1:
        raise ValueError(f"beta_decay = {beta_decay}: must be in [0, 1]")
    history = []
    for index in range(start, rounds):
        started = time.perf_counter()
        share = beta(index, beta_decay)
        samples = student.collect(index, share)
        losses = student.fit(index)
        done = ImitationRound(index, share, samples, losses, time.perf_counter() - started)
        student.report(done, started)
        history.append(done)
    return history
