"""A trained CALF policy as a decision-maker: load it, reset it per episode, ask for actions.

Hides the difference between feed-forward PPO and RecurrentPPO (whose LSTM state is carried
from one decision to the next and cleared at episode start).

Actions are ``greedy`` (the most likely one) or ``sampled`` from the policy's distribution, the
policy PPO trained. Greedy suits CartPole; a partially observed grid behind a network is
another matter: there greedy decisions repeat themselves in loops that sampling leaves
(``EnvSpec.eval_actions`` picks per environment; see docs/calf.md for the figures).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from trainer.lab.calf.calf_envs import EnvSpec

ACTION_CHOICES = ("greedy", "sampled")


class PolicyRunner:
    """Actions from a saved SB3 policy, one decision per control period.

    ``model_path``: the run's ``model.json`` + ``model.safetensors`` (`trainer.library.run_files`;
    naming ``model.zip`` reads them too; SB3's ``model.zip`` itself, a pickle, only with
    ``trust_pickle``). ``actions``: "greedy" or "sampled" (``ACTION_CHOICES``); "" is the
    environment's ``EnvSpec.eval_actions``.
    """

    def __init__(self, model_path: str | Path, spec: EnvSpec, actions: str = "",
                 trust_pickle: bool = False) -> None:
        import torch

        from trainer.library.run_files import load_policy

        actions = actions or spec.eval_actions
        if actions not in ACTION_CHOICES:
            raise ValueError(f"actions={actions!r} is not one of {', '.join(ACTION_CHOICES)}")
        self.actions = actions
        self._deterministic = actions == "greedy"
        torch.set_num_threads(1)
        self.model: Any = load_policy(model_path, trust_pickle=trust_pickle,
                                      algo="RecurrentPPO" if spec.recurrent else "PPO")
        self.recurrent = spec.recurrent
        self._state: Any = None
        self._start = np.ones((1,), dtype=bool)

    def fork(self) -> PolicyRunner:
        """A runner sharing this one's model with its own episode state (one per session)."""
        twin = copy.copy(self)
        twin.reset()
        return twin

    def reset(self, seed: int | None = None) -> None:
        """Forget the previous episode (LSTM state); ``seed`` fixes sampled actions' draws."""
        self._state = None
        self._start = np.ones((1,), dtype=bool)
        if seed is not None and not self._deterministic:
            import torch

            torch.manual_seed(seed)  # SB3 samples from torch's global generator

    def act(self, obs: np.ndarray) -> int | np.ndarray:
        """The action (an int64 vector for a plan) for the (augmented) observation ``obs``."""
        if self.recurrent:
            action, self._state = self.model.predict(
                obs[None], state=self._state, episode_start=self._start,
                deterministic=self._deterministic
            )
            self._start = np.zeros((1,), dtype=bool)
            return _as_action(action[0])
        action, _ = self.model.predict(obs, deterministic=self._deterministic)
        return _as_action(action)


def _as_action(action: np.ndarray) -> int | np.ndarray:
    """An int for one discrete action, an int64 vector for a plan of them."""
    flat = np.asarray(action).reshape(-1)
    return int(flat[0]) if flat.size == 1 else flat.astype(np.int64)
