"""Small deterministic environments and rule units shared by the graph tests."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from trainer.library.graph import Context, Decision, GraphSpec, RuleUnit, UnitSpec

# A two-unit graph: the device-side root "m" delegates to the desktop unit "r", which acts
# on the parity of its observation.
GRAPH = """
[graph]
root = "m"
max_depth = 1

[units.m]
entry = "tests.trainer.graph_helpers:first_successor"
edges = ["r"]

[units.r]
entry = "tests.trainer.graph_helpers:act_parity"
placement = "desktop"
"""


class CountEnv(gym.Env):
    """Observation [t, last action]; reward 1 per step; ends after ``length`` steps."""

    def __init__(self, length: int = 20) -> None:
        self.length = length
        self.observation_space = gym.spaces.Box(-1e6, 1e6, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(3)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, -1.0], np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.array([self.t, float(action)], np.float32)
        return obs, 1.0, False, self.t >= self.length, {}


def acts(action: int):
    """A rule that always acts."""
    return lambda obs, ctx: Decision.act(action)


def spec(units: dict[str, dict], root: str = "m", max_depth: int | None = None) -> GraphSpec:
    return GraphSpec({n: UnitSpec(n, **kw) for n, kw in units.items()}, root, max_depth)


def rule(name: str, fn) -> RuleUnit:
    return RuleUnit(name, fn)


def first_successor(obs, ctx: Context) -> Decision:
    return Decision.delegate(ctx.successors[0])


def events_of(trace, *kinds: str) -> list[tuple]:
    """(event, step, unit) triples of the chosen kinds, for hand-checked sequences."""
    return [(e["event"], e["step"], e.get("by", e["unit"])) for e in trace.events
            if e["event"] in kinds]


def act_parity(obs, ctx: Context) -> Decision:
    """Act with the step count modulo 3 (a remote-hostable rule)."""
    return Decision.act(int(obs[0]) % 3)
