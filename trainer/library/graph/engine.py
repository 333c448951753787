"""The policy-graph execution engine: one active unit, a call stack, commitment bounds.

Rules (thesis section 5.3.3), as enforced here:

- At each environment step the active unit (top of the call stack) emits an environment
  action, ``delegate(v)`` along an edge ``u -> v``, or ``return``. Routing decisions do not
  consume a step; the engine resolves them until some unit acts.
- ``k`` counts the environment actions an invocation has emitted. When ``k`` reaches
  ``k_max`` the invocation is force-returned before it may act again (``forced_return``).
- A return before ``k_min`` is refused: the engine records ``refused`` and asks the unit once
  more with ``ctx.can_return = False``; returning again is a GraphRuntimeError. The root never
  returns (it has no caller), so its returns are refused the same way.
- Depth counts calls below the root; a delegation that would exceed ``max_depth`` is refused
  the same way (``ctx.can_delegate = False``). A delegation along an absent edge is an error.
- A unit with ``termination(obs) -> p`` (a learned beta(s)) is returned with probability ``p``
  at each step once ``k >= k_min``, before it decides.
- A remote unit that misses its deadline raises DeadlineMissed; the engine records
  ``fallback`` and its designated local unit acts for the rest of that invocation. The next
  invocation (the next call boundary) tries the remote unit again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trainer.library.graph.call_trace import TraceWriter
from trainer.library.graph.decision import Context, Decision
from trainer.library.graph.graph_errors import DeadlineMissed, GraphRuntimeError
from trainer.library.graph.graph_spec import GraphSpec
from trainer.library.graph.units import Unit


@dataclass
class CallFrame:
    """One invocation on the call stack."""

    unit: str
    caller: str | None
    active: str
    k: int = 0


@dataclass
class EpisodeResult:
    """What one episode produced."""

    ret: float
    steps: int
    decisions: int
    latencies_s: list[float] = field(default_factory=list)
    held_steps: int = 0
    fallbacks: int = 0
    info: dict[str, Any] = field(default_factory=dict)


class PolicyGraph:
    """Runs a validated GraphSpec over units; see the module docstring for the rules.

    ``control_period_s`` makes the environment real-time: a decision that took ``L`` seconds
    lets ``floor(L / period)`` environment steps pass with ``hold_action`` (``"last"``: the
    previous action) before its action is applied. ``None`` waits for every decision.
    """

    def __init__(
        self,
        spec: GraphSpec,
        units: Mapping[str, Unit],
        *,
        trace: TraceWriter | None = None,
        control_period_s: float | None = None,
        hold_action: Any = "last",
        seed: int = 0,
    ) -> None:
        self.spec = spec.validate()
        missing = [name for name in spec.units if name not in units]
        if missing:
            raise ValueError(f"unit {missing[0]!r} is in the graph but was not provided")
        self.units = dict(units)
        self.trace = trace
        self.control_period_s = control_period_s
        self.hold_action = hold_action
        self._rng = np.random.default_rng(seed)
        self._max_hops = 2 * (spec.max_depth or len(spec.units)) + 4
        self.stack: list[CallFrame] = []
        self.episode = -1
        self.step_count = 0
        self.episode_return = 0.0
        self.last_latency_s = 0.0
        self.fallbacks = 0

    # ------------------------------------------------------------------ stepping

    def reset(self) -> None:
        """Start a new episode with only the root invocation on the stack."""
        self.episode += 1
        self.step_count = 0
        self.episode_return = 0.0
        root = self.spec.root
        self.stack = [CallFrame(root, None, root)]
        for unit in self.units.values():
            if hasattr(unit, "reset"):
                unit.reset()
        self._emit("episode_start", root)

    def act(self, obs: Any) -> Any:
        """Resolve routing until a unit emits an environment action; return that action."""
        if not self.stack:
            raise GraphRuntimeError("act() before reset()")
        t0 = time.perf_counter()
        refused: str | None = None
        for _ in range(self._max_hops):
            frame = self.stack[-1]
            spec = self.spec.units[frame.unit]
            is_root = len(self.stack) == 1
            if not is_root and spec.k_max is not None and frame.k >= spec.k_max:
                self._pop("forced_return")
                continue
            unit = self.units[frame.active]
            if (not is_root and refused is None and frame.k >= spec.k_min
                    and hasattr(unit, "termination")
                    and self._rng.random() < float(unit.termination(obs))):
                self._pop("return", reason="termination")
                continue
            ctx = self._context(frame, refused)
            try:
                decision = unit.decide(obs, ctx)
            except DeadlineMissed as missed:
                self._fall_back(frame, missed)
                continue
            if decision.kind == "act":
                frame.k += 1
                self.last_latency_s = time.perf_counter() - t0
                self._emit("act", frame.unit, by=frame.active, k=frame.k,
                           action=decision.action, latency_ms=1e3 * self.last_latency_s)
                return decision.action
            if refused is not None and decision.kind == refused:
                raise GraphRuntimeError(
                    f"unit {frame.active!r} repeated a refused {refused} at step "
                    f"{self.step_count} (k={frame.k}, k_min={spec.k_min}, depth="
                    f"{len(self.stack) - 1}, max_depth={self.spec.max_depth})")
            refused = self._route(frame, decision, ctx)
        raise GraphRuntimeError(
            f"no unit acted after {self._max_hops} routing decisions at step {self.step_count} "
            f"(stack: {' > '.join(f.unit for f in self.stack)})")

    def record(self, reward: float) -> None:
        """Account one environment step's reward."""
        self.step_count += 1
        self.episode_return += float(reward)

    def end_episode(self, **info: Any) -> None:
        """Close the episode's trace (every open invocation ends here)."""
        self._emit("episode_end", self.stack[0].unit if self.stack else self.spec.root, **info)

    # ------------------------------------------------------------------ episodes

    def run_episode(self, env: Any, *, seed: int | None = None,
                    max_steps: int | None = None) -> EpisodeResult:
        """Run one episode of a Gymnasium env under this graph (real-time if configured)."""
        obs, _ = env.reset(seed=seed)
        self.reset()
        fallbacks0 = self.fallbacks
        latencies: list[float] = []
        held = 0
        last_action = None
        done = False
        info: dict[str, Any] = {}
        while not done and (max_steps is None or self.step_count < max_steps):
            action = self.act(obs)
            latencies.append(self.last_latency_s)
            for _ in range(self._hold_steps(self.last_latency_s, last_action)):
                obs, reward, term, trunc, info = env.step(self._held(last_action))
                self.record(reward)
                held += 1
                done = term or trunc
                if done:
                    break
            if done:
                break
            obs, reward, term, trunc, info = env.step(action)
            self.record(reward)
            last_action = action
            done = term or trunc
        self.end_episode(held_steps=held)
        return EpisodeResult(self.episode_return, self.step_count, len(latencies), latencies,
                             held, self.fallbacks - fallbacks0, dict(info))

    def _hold_steps(self, latency_s: float, last_action: Any) -> int:
        if self.control_period_s is None or (last_action is None and self.hold_action == "last"):
            return 0
        return math.floor(latency_s / self.control_period_s)

    def _held(self, last_action: Any) -> Any:
        return last_action if self.hold_action == "last" else self.hold_action

    # ------------------------------------------------------------------ internals

    def _context(self, frame: CallFrame, refused: str | None) -> Context:
        spec = self.spec.units[frame.unit]
        depth = len(self.stack) - 1
        max_depth = self.spec.max_depth
        return Context(
            unit=frame.unit, step=self.step_count, k=frame.k, depth=depth, caller=frame.caller,
            successors=spec.edges,
            can_return=depth > 0 and frame.k >= spec.k_min,
            can_delegate=max_depth is None or depth < max_depth,
            refused=refused,
        )

    def _route(self, frame: CallFrame, decision: Decision, ctx: Context) -> str | None:
        """Apply a delegate/return; return the kind refused (to re-ask), or None."""
        if decision.kind == "delegate":
            target = decision.target
            if target not in ctx.successors:
                raise GraphRuntimeError(
                    f"unit {frame.unit!r} delegated along absent edge {frame.unit!r} -> "
                    f"{target!r} (edges: {', '.join(ctx.successors) or 'none'})")
            if not ctx.can_delegate:
                self._emit("refused", frame.unit, kind="delegate", to=target)
                return "delegate"
            self._emit("call", frame.unit, to=target)
            self.stack.append(CallFrame(target, frame.unit, target))
            return None
        if decision.kind == "return":
            if not ctx.can_return:
                self._emit("refused", frame.unit, kind="return", k=frame.k)
                return "return"
            self._pop("return", reason="unit")
            return None
        raise GraphRuntimeError(f"unit {frame.active!r} emitted unknown decision {decision!r}")

    def _pop(self, event: str, **fields: Any) -> None:
        frame = self.stack.pop()
        self._emit(event, frame.unit, to=frame.caller, k=frame.k, **fields)

    def _fall_back(self, frame: CallFrame, missed: DeadlineMissed) -> None:
        fallback = self.spec.units[frame.active].fallback
        if fallback is None:
            raise GraphRuntimeError(f"unit {frame.active!r} missed its deadline and has no "
                                    "fallback") from missed
        self.fallbacks += 1
        self._emit("fallback", frame.unit, frm=frame.active, to=fallback,
                   latency_ms=1e3 * missed.waited_s)
        frame.active = fallback

    def _emit(self, event: str, unit: str, **fields: Any) -> None:
        if self.trace is not None:
            self.trace.emit(event, episode=self.episode, step=self.step_count, unit=unit,
                            depth=max(0, len(self.stack) - 1), reward=self.episode_return,
                            **fields)
