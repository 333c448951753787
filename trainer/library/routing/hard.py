"""Hard routing over K specialists as a policy graph, trained by the thesis's template.

The graph: a router (root) with an edge to each specialist; specialists have
``k_min = k_max = H`` (fixed-horizon calls). The engine runs every rollout, so training,
evaluation and deployment share one set of execution rules. After each rollout the specialists
are updated on their unit-local step buffers, then the router on the call-level buffer
(PPO for both), with the anti-collapse penalty on the router and an optional switching penalty.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from trainer.library.graph.call_trace import TraceWriter
from trainer.library.graph.decision import Context, Decision
from trainer.library.graph.engine import PolicyGraph
from trainer.library.graph.graph_spec import GraphSpec, UnitSpec
from trainer.library.routing.buffers import CallBuffer, StepBuffer
from trainer.library.routing.nets import GridActorCritic, NetFactory, grid_nets, grid_tensor
from trainer.library.routing.penalty import UsagePenalty, switching_penalty
from trainer.library.routing.ppo import PPOConfig, ppo_update
from trainer.library.routing.routing_metrics import RoutingMetrics, metrics_from_trace

ROUTER = "router"


def specialist_names(k: int) -> list[str]:
    """``expert0`` .. ``expert{k-1}``."""
    return [f"expert{i}" for i in range(k)]


def specialists_graph(k: int, horizon: int) -> GraphSpec:
    """Router -> K specialists, each call committed for exactly ``horizon`` steps."""
    names = specialist_names(k)
    units = {ROUTER: UnitSpec(ROUTER, edges=tuple(names), k_min=0)}
    units |= {n: UnitSpec(n, k_min=horizon, k_max=horizon) for n in names}
    return GraphSpec(units, ROUTER, max_depth=1).validate()


@dataclass
class HardConfig:
    """One hard-routing run."""

    k: int = 6
    horizon: int = 10
    steps: int = 40_000
    n_steps: int = 1024
    anti_collapse: UsagePenalty | None = field(default_factory=UsagePenalty)
    switch_coef: float = 0.0
    seed: int = 0
    ppo: PPOConfig = field(default_factory=PPOConfig)


class _Sampler:
    """Shared by the learned units: a net, a generator, greedy or sampled, and a recorder."""

    def __init__(self, net: GridActorCritic, gen: torch.Generator, to_tensor: Callable) -> None:
        self.net = net
        self.gen = gen
        self.to_tensor = to_tensor
        self.greedy = False
        self.forwards = 0

    @torch.no_grad()
    def sample(self, obs: np.ndarray) -> tuple[int, float, float, torch.Tensor]:
        self.forwards += 1
        log_probs, value = self.net(self.to_tensor(obs))
        if self.greedy:
            a = int(torch.argmax(log_probs[0]))
        else:
            a = int(torch.multinomial(log_probs[0].exp(), 1, generator=self.gen))
        return a, float(log_probs[0, a]), float(value[0]), log_probs[0]


class SpecialistUnit:
    """A learned specialist: samples an action and records it in its own step buffer."""

    def __init__(self, name: str, sampler: _Sampler) -> None:
        self.name = name
        self.sampler = sampler
        self.buffer = StepBuffer()
        self.recording = True

    def decide(self, obs: np.ndarray, ctx: Context) -> Decision:
        a, logp, value, _ = self.sampler.sample(obs)
        if self.recording:
            self.buffer.add(obs, a, logp, value)
        return Decision.act(a)


class RouterUnit:
    """The learned router: picks a specialist at each call boundary, records call transitions."""

    def __init__(self, names: list[str], sampler: _Sampler, on_call: Callable) -> None:
        self.name = ROUTER
        self.names = names
        self.sampler = sampler
        self._on_call = on_call

    def decide(self, obs: np.ndarray, ctx: Context) -> Decision:
        i, logp, value, _ = self.sampler.sample(obs)
        self._on_call(obs, i, logp, value)
        return Decision.delegate(self.names[i])


class HardRouting:
    """Router and specialists, the engine that runs them, and the training loop."""

    def __init__(self, env_fn: Callable[[], Any], cfg: HardConfig,
                 to_tensor: Callable[[np.ndarray], torch.Tensor] = grid_tensor,
                 make_nets: NetFactory = grid_nets) -> None:
        self.cfg = cfg
        self.env = env_fn()
        torch.manual_seed(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed)
        self._gen = gen
        n_actions = int(self.env.action_space.n)
        self.names = specialist_names(cfg.k)
        self.router_net, self.expert_nets = make_nets(cfg.k, n_actions)
        self.to_tensor = to_tensor
        self.router = RouterUnit(self.names, _Sampler(self.router_net, gen, to_tensor),
                                 self._on_call)
        self.experts = {n: SpecialistUnit(n, _Sampler(net, gen, to_tensor))
                        for n, net in zip(self.names, self.expert_nets, strict=True)}
        self.spec = specialists_graph(cfg.k, cfg.horizon)
        self.calls = CallBuffer()
        self._prev_choice: int | None = None
        self._active: str | None = None
        self._recording = True
        opt = dict(lr=cfg.ppo.lr, eps=cfg.ppo.eps)
        self.router_opt = torch.optim.Adam(self.router_net.parameters(), **opt)
        self.expert_opts = [torch.optim.Adam(n.parameters(), **opt) for n in self.expert_nets]
        self.history: list[dict[str, float]] = []

    # the router's boundary hook: close the previous call and the previous unit's segment
    def _on_call(self, obs: np.ndarray, choice: int, logp: float, value: float) -> None:
        if not self._recording:
            return
        self.calls.finish(obs, done=False)
        if self._active is not None:
            self.experts[self._active].buffer.end_segment(obs)
        bonus = switching_penalty(self._prev_choice, choice, self.cfg.switch_coef)
        self.calls.start(obs, choice, logp, value, bonus)
        self._prev_choice = choice

    def graph(self, trace: TraceWriter | None = None, seed: int = 0) -> PolicyGraph:
        """A PolicyGraph over the current networks."""
        return PolicyGraph(self.spec, {ROUTER: self.router, **self.experts}, trace=trace,
                           seed=seed)

    def train(self, progress: Callable[[dict[str, float]], None] | None = None) -> None:
        """Alternate rollouts and updates until ``cfg.steps`` environment steps."""
        cfg = self.cfg
        graph = self.graph(seed=cfg.seed)
        obs, _ = self.env.reset(seed=cfg.seed)
        self._start_episode(graph)
        done_steps, ep_ret, returns, t0 = 0, 0.0, [], time.perf_counter()
        while done_steps < cfg.steps:
            for _ in range(cfg.n_steps):
                action = graph.act(obs)
                self._active = graph.stack[-1].active
                obs, r, term, trunc, _ = self.env.step(action)
                graph.record(r)
                ep_ret += float(r)
                self.experts[self._active].buffer.reward(float(r), bool(term))
                self.calls.reward(float(r), cfg.ppo.gamma)
                done_steps += 1
                if term or trunc:
                    if trunc and not term:
                        self.experts[self._active].buffer.end_segment(obs)
                    self.calls.finish(obs, done=bool(term), cut=True)
                    graph.end_episode()
                    returns.append(ep_ret)
                    ep_ret = 0.0
                    obs, _ = self.env.reset()
                    self._start_episode(graph)
            if self._active is not None:
                self.experts[self._active].buffer.end_segment(obs)
            self.calls.finish(obs, done=False, cut=True)
            stats = self._update()
            stats.update(steps=done_steps, mean_return=float(np.mean(returns[-20:]))
                         if returns else float("nan"), elapsed_s=time.perf_counter() - t0)
            self.history.append(stats)
            if progress:
                progress(stats)
            for unit in self.experts.values():
                unit.buffer = StepBuffer()
            self.calls = CallBuffer()
            self._active = None
            # the invocation in progress continues into the next rollout as a fresh segment
        self.env.close()

    def _start_episode(self, graph: PolicyGraph) -> None:
        self._prev_choice = None
        self._active = None
        graph.reset()

    def _value_fn(self, net: GridActorCritic) -> Callable[[np.ndarray], np.ndarray]:
        def values(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return net(self.to_tensor(obs))[1].numpy()
        return values

    def _update(self) -> dict[str, float]:
        cfg, ppo = self.cfg, self.cfg.ppo
        out: dict[str, float] = {}
        for name, net, opt in zip(self.names, self.expert_nets, self.expert_opts, strict=True):
            buf = self.experts[name].buffer
            if len(buf) < 2:
                continue
            ppo_update(net, opt, buf.batch(self._value_fn(net), ppo.gamma, ppo.gae_lambda,
                                           self.to_tensor), ppo, self._gen)
        if len(self.calls) >= 2:
            batch = self.calls.batch(self._value_fn(self.router_net), ppo.gamma, ppo.gae_lambda,
                                     self.to_tensor)
            mb = PPOConfig(**{**ppo.__dict__, "minibatch": min(ppo.minibatch, len(batch))})
            out = ppo_update(self.router_net, self.router_opt, batch, mb, self._gen,
                             extra_loss=cfg.anti_collapse)
        return out

    def evaluate(self, episodes: int, seed: int, env_fn: Callable[[], Any] | None = None,
                 trace: TraceWriter | None = None, greedy: bool = True
                 ) -> tuple[list[float], RoutingMetrics]:
        """Episodes through the engine (greedy or sampled); per-episode returns and metrics."""
        trace = trace or TraceWriter()
        env = env_fn() if env_fn else self.env
        self._recording = False
        samplers = [self.router.sampler] + [u.sampler for u in self.experts.values()]
        for s in samplers:
            s.greedy = greedy
        for u in self.experts.values():
            u.recording = False
        graph = self.graph(trace=trace, seed=seed)
        try:
            returns = [graph.run_episode(env, seed=seed + i).ret for i in range(episodes)]
        finally:
            self._recording = True
            for s in samplers:
                s.greedy = False
            for u in self.experts.values():
                u.recording = True
        return returns, metrics_from_trace(trace.events, self.names)
