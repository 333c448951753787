"""A trained CALF policy as a decision-maker: load it, reset it per episode, ask for actions.

Hides the difference between feed-forward PPO and RecurrentPPO (whose LSTM state is carried
from one decision to the next and cleared at episode start).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from trainer.calf.envs import EnvSpec


class PolicyRunner:
    """Deterministic actions from a saved SB3 model, one decision per control period."""

    def __init__(self, model_path: str | Path, spec: EnvSpec) -> None:
        import torch

        torch.set_num_threads(1)
        if spec.recurrent:
            from sb3_contrib import RecurrentPPO

            self.model: Any = RecurrentPPO.load(model_path, device="cpu")
        else:
            from stable_baselines3 import PPO

            self.model = PPO.load(model_path, device="cpu")
        self.recurrent = spec.recurrent
        self._state: Any = None
        self._start = np.ones((1,), dtype=bool)

    def fork(self) -> PolicyRunner:
        """A runner sharing this one's model with its own episode state (one per session)."""
        twin = copy.copy(self)
        twin.reset()
        return twin

    def reset(self) -> None:
        """Forget the previous episode (LSTM state)."""
        self._state = None
        self._start = np.ones((1,), dtype=bool)

    def act(self, obs: np.ndarray) -> int | np.ndarray:
        """The action (an int64 vector for a plan) for the (augmented) observation ``obs``."""
        if self.recurrent:
            action, self._state = self.model.predict(
                obs[None], state=self._state, episode_start=self._start, deterministic=True
            )
            self._start = np.zeros((1,), dtype=bool)
            return _as_action(action[0])
        action, _ = self.model.predict(obs, deterministic=True)
        return _as_action(action)


def _as_action(action: np.ndarray) -> int | np.ndarray:
    """An int for one discrete action, an int64 vector for a plan of them."""
    flat = np.asarray(action).reshape(-1)
    return int(flat[0]) if flat.size == 1 else flat.astype(np.int64)
