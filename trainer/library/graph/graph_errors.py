"""Errors raised while a policy graph runs."""

from __future__ import annotations


class GraphRuntimeError(RuntimeError):
    """A unit broke the execution rules (absent edge, repeated refused decision, routing loop)."""


class DeadlineMissed(Exception):
    """A remote unit did not answer within its deadline (the engine falls back locally)."""

    def __init__(self, unit: str, deadline_s: float, waited_s: float) -> None:
        super().__init__(f"unit {unit!r} missed its deadline of {deadline_s * 1e3:.1f} ms")
        self.unit = unit
        self.deadline_s = deadline_s
        self.waited_s = waited_s
