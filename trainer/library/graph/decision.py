"""What a policy unit emits at a step, and what it is told about its invocation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

DecisionKind = Literal["act", "delegate", "return"]


@dataclass(frozen=True, slots=True)
class Decision:
    """One unit output: an environment action, a delegation to a successor, or a return."""

    kind: DecisionKind
    action: Any = None
    target: str | None = None

    @staticmethod
    def act(action: Any) -> Decision:
        """Apply ``action`` to the environment."""
        return Decision("act", action=action)

    @staticmethod
    def delegate(target: str) -> Decision:
        """Call the unit ``target`` (there must be an edge to it)."""
        return Decision("delegate", target=target)

    @staticmethod
    def ret() -> Decision:
        """Return control to the caller."""
        return Decision("return")


def as_decision(value: Any) -> Decision:
    """A unit may return a bare environment action; wrap it as ``Decision.act``."""
    return value if isinstance(value, Decision) else Decision.act(value)


@dataclass(slots=True)
class Context:
    """What the active unit knows about its own invocation when it decides.

    ``k`` is the number of environment actions this invocation has emitted so far;
    ``can_return`` is False before ``k_min`` (and always for the root); ``can_delegate`` is
    False when a call would exceed the graph's maximum depth. ``refused`` names the decision
    kind the engine just refused, when the unit is being asked a second time.
    """

    unit: str
    step: int
    k: int
    depth: int
    caller: str | None
    successors: tuple[str, ...]
    can_return: bool
    can_delegate: bool
    refused: str | None = None
