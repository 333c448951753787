"""A linear state policy trained by random search, robust to noise on what it observes.

For a pixel student the best teacher is not the strongest one but the one it can imitate: a
teacher whose action is the sign of a linear function of the state (CartPole: push right when
``k . (x, x_dot, theta, theta_dot) > 0``), trained so that it still balances when its
observations carry Gaussian noise of the size a pixel estimate has. Its decision boundary is
one hyperplane, and a student whose estimate of the velocities is off by that much still acts
well enough. Training is basic random search (Mania et al. 2018, "Simple random search
provides a competitive approach to reinforcement learning", ARS V1 with the best directions):
seconds on one core.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class LinearTeacher:
    """``action = 1 if gains . state > 0 else 0`` (two discrete actions)."""

    gains: np.ndarray
    kind = "linear"  # the "type" of its teacher.json

    def predict(self, states: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        """SB3's ``predict`` signature: (actions, None) for a batch of states."""
        return (np.asarray(states, np.float32) @ self.gains > 0).astype(np.int64), None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"type": self.kind, "gains": self.gains.tolist()})
                              + "\n")

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> LinearTeacher:
        """The teacher a teacher.json holds (its parsed contents)."""
        return cls(np.asarray(saved["gains"], np.float32))

    @classmethod
    def load(cls, path: str | Path) -> LinearTeacher:
        return cls.from_saved(json.loads(Path(path).read_text()))


def episode_return(env: Any, gains: np.ndarray, noise: np.ndarray, rng: np.random.Generator,
                   seed: int) -> float:
    """One episode of the linear policy acting on observations with Gaussian ``noise``."""
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        seen = obs + noise * rng.standard_normal(len(obs))
        obs, reward, terminated, truncated, _ = env.step(int(seen @ gains > 0))
        total += float(reward)
        done = terminated or truncated
    return total


def train_linear_teacher(env_id: str, noise: tuple[float, ...], target: float,
                         max_steps: int = 1_000_000, iterations: int = 100, directions: int = 8,
                         best: int = 4, step: float = 0.02, explore: float = 0.05,
                         episodes: int = 2, seed: int = 0) -> tuple[LinearTeacher, float, int]:
    """Random search for gains whose mean return under observation ``noise`` reaches
    ``target``, within ``iterations`` and about ``max_steps`` environment steps; returns
    (teacher, its mean return over 8 noisy episodes, environment steps)."""
    import gymnasium as gym

    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    sigma = np.asarray(noise, np.float64)
    n = env.observation_space.shape[0]
    gains = np.zeros(n)
    steps, score, episode_seed = 0, float("-inf"), seed * 100_000

    def noisy_return(k: np.ndarray, count: int) -> float:
        nonlocal steps, episode_seed
        returns = []
        for _ in range(count):
            returns.append(episode_return(env, k, sigma, rng, episode_seed))
            episode_seed += 1
            steps += int(returns[-1])
        return float(np.mean(returns))

    try:
        for _ in range(iterations):
            deltas = rng.standard_normal((directions, n))
            plus = np.array([noisy_return(gains + explore * d, episodes) for d in deltas])
            minus = np.array([noisy_return(gains - explore * d, episodes) for d in deltas])
            top = np.argsort(-np.maximum(plus, minus))[:best]
            spread = np.concatenate([plus[top], minus[top]]).std() or 1.0
            gains = gains + step / (best * spread) * ((plus[top] - minus[top]) @ deltas[top])
            if min(plus.max(), minus.max()) >= target or steps >= max_steps:
                score = noisy_return(gains, 8)  # worth a proper check, or the last
                if score >= target or steps >= max_steps:
                    break
        else:
            score = noisy_return(gains, 8)
    finally:
        env.close()
    return LinearTeacher(gains.astype(np.float32)), score, steps
