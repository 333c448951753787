"""Policy units: rule-based callables and learned models (SB3 or torch) behind one interface.

Every unit has ``name`` and ``decide(obs, ctx) -> Decision`` and may define
``termination(obs) -> float`` (a learned termination probability beta(s)) and ``reset()``.
Remote units live in ``trainer.library.graph.remote``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from trainer.library.graph.decision import Context, Decision, as_decision


@runtime_checkable
class Unit(Protocol):
    """The interface the engine drives."""

    name: str

    def decide(self, obs: Any, ctx: Context) -> Decision:
        """The unit's output for observation ``obs``."""
        ...


class RuleUnit:
    """A rule-based unit: ``fn(obs, ctx)`` returns a Decision or a bare environment action."""

    def __init__(self, name: str, fn: Callable[[Any, Context], Any],
                 termination: Callable[[Any], float] | None = None) -> None:
        self.name = name
        self._fn = fn
        if termination is not None:
            self.termination = termination

    def decide(self, obs: Any, ctx: Context) -> Decision:
        return as_decision(self._fn(obs, ctx))


class SB3Unit:
    """A leaf unit around a Stable-Baselines3 model: acts with ``model.predict``."""

    def __init__(self, name: str, model: Any, *, deterministic: bool = True,
                 termination: Callable[[Any], float] | None = None) -> None:
        self.name = name
        self.model = model
        self.deterministic = deterministic
        if termination is not None:
            self.termination = termination

    def decide(self, obs: Any, ctx: Context) -> Decision:
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return Decision.act(_scalar(action))


class TorchUnit:
    """A leaf unit around a torch module mapping a batch of observations to action logits.

    The action is the argmax (``deterministic``) or a sample from the categorical logits.
    ``preprocess`` turns one raw observation into the module's input tensor (batch of one).
    """

    def __init__(self, name: str, module: Any, *, preprocess: Callable[[Any], Any] | None = None,
                 deterministic: bool = True, seed: int = 0,
                 termination: Callable[[Any], float] | None = None) -> None:
        import torch

        self.name = name
        self.module = module.eval()
        self.deterministic = deterministic
        self._torch = torch
        self._pre = preprocess or (lambda o: torch.as_tensor(np.asarray(o), dtype=torch.float32)
                                   .unsqueeze(0))
        self._gen = torch.Generator().manual_seed(seed)
        if termination is not None:
            self.termination = termination

    def decide(self, obs: Any, ctx: Context) -> Decision:
        torch = self._torch
        with torch.no_grad():
            logits = self.module(self._pre(obs))
            if isinstance(logits, tuple):
                logits = logits[0]
            if self.deterministic:
                action = int(torch.argmax(logits, dim=-1)[0])
            else:
                probs = torch.softmax(logits, dim=-1)
                action = int(torch.multinomial(probs, 1, generator=self._gen)[0, 0])
        return Decision.act(action)


def _scalar(action: Any) -> Any:
    arr = np.asarray(action)
    if arr.ndim == 0 or arr.size == 1:
        value = arr.reshape(()).item()
        return int(value) if arr.dtype.kind in "iu" else value
    return arr
