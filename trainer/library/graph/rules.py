"""Rule-based managers used by the deployment examples (thesis section 8.6.3)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from trainer.library.graph.decision import Context, Decision

_KEY = 5  # minigrid OBJECT_TO_IDX["key"]


def cartpole_manager(*, stabiliser: str = "stabiliser", recenter: str = "recenter",
                     angle_deg: float = 5.0) -> Callable[[Any, Context], Decision]:
    """Delegate to ``stabiliser`` when |theta| > ``angle_deg``, otherwise to ``recenter``."""
    limit = math.radians(angle_deg)

    def decide(obs: Any, ctx: Context) -> Decision:
        return Decision.delegate(stabiliser if abs(float(obs[2])) > limit else recenter)

    return decide


def has_key(obs: Any) -> bool:
    """Whether a MiniGrid agent carries a key: the partial view shows it in the agent's cell."""
    image = obs["image"] if isinstance(obs, dict) else obs
    image = np.asarray(image)
    cols, rows = image.shape[:2]  # minigrid images are indexed [x, y]; the agent is bottom-centre
    return int(image[cols // 2, rows - 1, 0]) == _KEY


def doorkey_manager(*, key_unit: str = "key", goal_unit: str = "goal"
                    ) -> Callable[[Any, Context], Decision]:
    """Delegate to ``goal_unit`` once the agent has the key, otherwise to ``key_unit``."""

    def decide(obs: Any, ctx: Context) -> Decision:
        return Decision.delegate(goal_unit if has_key(obs) else key_unit)

    return decide


def has_key_beta(obs: Any) -> float:
    """Termination for a key-fetching unit: return as soon as the key is carried."""
    return 1.0 if has_key(obs) else 0.0


_FIVE_DEG = math.radians(5.0)


def pole_tilted(obs: Any) -> float:
    """Termination for CartPole recentering: return once |theta| exceeds 5 degrees."""
    return 1.0 if abs(float(obs[2])) > _FIVE_DEG else 0.0


def pole_upright(obs: Any) -> float:
    """Termination for CartPole stabilising: return once |theta| is back within 5 degrees."""
    return 1.0 if abs(float(obs[2])) <= _FIVE_DEG else 0.0
